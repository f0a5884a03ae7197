# @package _global_
# Sizes of the default run (chosen to fit the 20-minute budget on this 2-core machine: docs/main_job.md, "Sizes and time").
demos: {episodes: 256, num_envs: 128}
base: {steps: 3000, batch_size: 256, warmup_steps: 200}
students: {steps: 1000, batch_size: 256, warmup_steps: 100}
banks: {rfd_samples: 4, resolver_samples: 32, resolver_observations: 2048, batch_size: 512}
resolver: {steps: 1500, batch_size: 256, warmup_steps: 100}
alignment: {delays: [10], states: 64, rollout_states: 64, samples: 128, k: 5}
closed_loop: {delays: [5, 10], episodes: 400, K: 32, pr_every_delay: [rfd]}
