# @package _global_
# The smallest sizes that still run every kind of stage (tests/test_resume.py, which also
# shortens the method lists): demonstrations, base policy, teacher banks, the three students,
# resolver, alignment on demonstration and rollout states, closed loop (sync, K = 1 and
# K proposals + PR), latency. The numbers mean nothing at this size.
demos: {episodes: 24, num_envs: 24}
base: {steps: 40, batch_size: 32, warmup_steps: 5}
students: {steps: 30, batch_size: 32, warmup_steps: 5}
banks: {rfd_samples: 2, resolver_samples: 8, resolver_observations: 64, batch_size: 256}
resolver: {steps: 30, batch_size: 32, warmup_steps: 5, hidden: [32]}
alignment: {delays: [10], states: 4, rollout_states: 4, samples: 16, k: 5}
closed_loop: {delays: [10], episodes: 8, K: 8, pr_every_delay: [rfd]}
latency: {ks: [1, 4], repeats: 2, warmup: 1}
