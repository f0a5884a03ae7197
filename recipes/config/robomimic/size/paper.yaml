# @package _global_
# The run that settles the pre-registered comparisons (docs/robomimic.md, "A run that settles them"):
# Lift and Square over the paper's delay grid d = 5..10, with PR at every delay for the methods the
# comparisons name. The training sizes are the default run's except the students' length, chosen from
# the training-length curve; the episodes per cell from the power computation (both in docs/robomimic.md).
# Resumable: the stage cache keeps every finished stage (a cut run continues where it stopped).
demos: {episodes: 64, num_envs: 16}
base: {steps: 3000, batch_size: 256, warmup_steps: 200}
students: {steps: 3000, batch_size: 256, warmup_steps: 100}   # the training-length curve (docs/results.md, 2026-12-24)
banks: {rfd_samples: 4, resolver_samples: 32, resolver_observations: 2048, batch_size: 512}
resolver: {steps: 1000, batch_size: 256, warmup_steps: 100}
alignment: {delays: [10], states: 32, rollout_states: 16, samples: 128, k: 5}
closed_loop:
  delays: [5, 6, 7, 8, 9, 10]
  episodes: 48
  K: 32
  pr_every_delay: [naive, rtc, ttrtc, rfd]   # every condition the pre-registered comparisons pool over
  # pre-registered 2026-12-24, before the grid run: docs/robomimic.md
  preregistered: [rfd_pr_vs_best_single, rfd_pr_vs_ttrtc_pr, rfd_pr_vs_naive_pr, pr_gain_rfd_vs_rtc, rfd_pr_retention]
