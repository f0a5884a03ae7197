# The delays the students train across.
train_max: 10                     # d in 0..train_max
law: uniform                      # or exponential (p(d) ~ exp(d_max - d))
