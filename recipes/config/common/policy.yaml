# The built-in flow backbone (MixerFlowPolicy keyword arguments; see benchmarks/bench_backbone.py).
width: 64
depth: 3
patch: 5                          # actions per token
time_dim: 16
