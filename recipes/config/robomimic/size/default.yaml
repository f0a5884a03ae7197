# @package _global_
# Sizes of the default run: Lift and Square in 52-60 min measured on this 2-core machine (docs/results.md);
# where a stage's time goes: docs/robomimic.md, "Where the time goes".
demos: {episodes: 64, num_envs: 16}
base: {steps: 3000, batch_size: 256, warmup_steps: 200}
students: {steps: 800, batch_size: 256, warmup_steps: 100}
banks: {rfd_samples: 4, resolver_samples: 32, resolver_observations: 2048, batch_size: 512}
resolver: {steps: 1000, batch_size: 256, warmup_steps: 100}
alignment: {delays: [10], states: 32, rollout_states: 16, samples: 128, k: 5}
closed_loop:
  delays: [10]
  episodes: 24
  K: 32
  pr_every_delay: [rfd]
  # pre-registered 2026-12-24, before the grid run: docs/robomimic.md
  preregistered: [rfd_pr_vs_best_single, rfd_pr_vs_ttrtc_pr, rfd_pr_vs_naive_pr, pr_gain_rfd_vs_rtc, rfd_pr_retention]
