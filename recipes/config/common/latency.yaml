# Latency of one proposal (each K) and one resolution (paper App. D.4).
ks: [1, 8, 16, 32]
repeats: 30
warmup: 3
