# Toy end-to-end example: train a flow chunk policy on a two-mode 2-D action dataset
# and sample from it. Override anything on the command line, e.g. `train.steps=200`.
seed: 0
data:
  num_examples: 8192
  horizon: 50
  weight: 0.7        # probability of the "right" mode
  sigma: 0.05
policy:
  width: 64
  depth: 3
  patch: 5
  time_dim: 16
train:
  steps: 1500
  batch_size: 256
  lr: 1.0e-3
  warmup_steps: 100
  time_sampler: beta
sample:
  num_observations: 16
  num_samples: 64     # K chunks per observation, sharing one encode
  num_steps: 10
hydra:
  run:
    dir: outputs/toy_flow/${now:%Y-%m-%d_%H-%M-%S}
  job:
    chdir: false
