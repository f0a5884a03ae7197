# @package _global_
# The baselines of docs/baselines.md, run where RFD+PR runs when methods.baselines lists them.
bid:                              # BID (Liu et al. 2025): backward coherence with the previous plan
  K: [16, 32]                     # proposals of `bid` (the VLA at o-); `bid_rfd` uses closed_loop.K, PR's
  decay: 0.5                      # rho: the weight of the overlap's i-th position is rho^i
a2c2:                             # A2C2's per-step correction head (arXiv 2509.23224), trained on the VLA's chunks
  steps: 2000
  batch_size: 256
  lr: 3.0e-4
  hidden: [256, 512]              # the authors' MLP
  observation_key: observation    # the head's observation: a vector entry of the demonstrations and the env's steps
