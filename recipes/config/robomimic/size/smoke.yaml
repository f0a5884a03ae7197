# @package _global_
# Reduced sizes: every kind of stage runs end to end through the real simulator in 75 s (measured;
# under three minutes in CI, tests/test_robomimic_recipe.py). The numbers mean nothing at this size.
tasks: [Lift]
robomimic:   # per-task demos and base overrides here (5 demos, chunks cut at events), to run them through the recipe
  Lift: {max_steps: 150, demos: {episodes: 5}, base: {event_cut: true}}
max_envs: 8
demos: {episodes: 6, num_envs: 4}
base: {steps: 60, batch_size: 64, warmup_steps: 10}
students: {steps: 30, batch_size: 64, warmup_steps: 5}
banks: {rfd_samples: 2, resolver_samples: 8, resolver_observations: 128, batch_size: 256}
resolver: {steps: 30, batch_size: 64, warmup_steps: 5, hidden: [64]}
alignment: {delays: [10], states: 4, rollout_states: 4, samples: 16, k: 5}
closed_loop:
  delays: [10]
  episodes: 4
  K: 8
  pr_every_delay: [rfd]
  # pre-registered 2026-12-24, before the grid run: docs/robomimic.md
  preregistered: [rfd_pr_vs_best_single, rfd_pr_vs_ttrtc_pr, rfd_pr_vs_naive_pr, pr_gain_rfd_vs_rtc, rfd_pr_retention]
latency: {ks: [1, 8], repeats: 3, warmup: 1}
methods:
  alignment: [ttrtc, rfd]
  closed_loop: [naive, rfd]
  baselines: [bid, bid_rfd, a2c2, a2c2_rfd]   # every baseline (docs/baselines.md) through the simulator
bid: {K: [8]}
a2c2: {steps: 30, batch_size: 64}
