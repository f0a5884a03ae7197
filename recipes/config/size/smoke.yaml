# @package _global_
# Reduced sizes: every stage runs end to end in about two minutes (CI's end-to-end test).
demos: {episodes: 48, num_envs: 48}
base: {steps: 150, batch_size: 64, warmup_steps: 20}
students: {steps: 100, batch_size: 64, warmup_steps: 10}
banks: {rfd_samples: 4, resolver_samples: 8, resolver_observations: 256, batch_size: 256}
resolver: {steps: 100, batch_size: 64, warmup_steps: 10, hidden: [64, 64]}
alignment: {delays: [10], states: 8, rollout_states: 8, samples: 32, k: 5}
closed_loop: {delays: [10], episodes: 24, K: 32, pr_every_delay: [rfd]}
latency: {ks: [1, 8], repeats: 5}
