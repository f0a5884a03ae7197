# @package _global_
# Offline and on a CPU, through the real LIBERO simulator, every stage end to end in a few
# minutes (CI: tests/test_libero_recipe.py): a tiny random-weight SmolVLA written locally, a
# LeRobotDataset recorded from scripted rollouts, two libero_goal tasks, 64-pixel cameras,
# short episodes. The numbers mean nothing at this size.
vla: {tiny: {image_size: 64}}       # its n_action_steps is its whole chunk (as LIBERO's checkpoint: 50 of 50): ignored
                                    # (π0 / π0.5 also read tiny.resolution: the model's image size, default 64)
dataset: {repo_id: local/libero_smoke, record: {episodes: 2, max_steps: 16, num_envs: 2}}
libero:
  suites: [libero_goal]
  task_ids: {libero_goal: [0, 1]}
  episodes_per_task: 1
  image_size: 64
  max_steps: {libero_goal: 16}
max_envs: 2
workers: 2                          # two stages at a time: both cores simulate
chunk: {H: 10, s: 4, N: 2}
banks: {rfd_samples: 2, resolver_samples: 4, resolver_observations: 16, batch_size: 16}
students: {steps: 4, batch_size: 4, lr: 1.0e-4, warmup_steps: 1, checkpoint_every: 500}
delays: {train_max: 3, law: uniform}
resolver: {steps: 4, batch_size: 8, lr: 1.0e-4, warmup_steps: 1, checkpoint_every: 500, hidden: [16]}
alignment: {delays: [3], states: 2, rollout_states: 2, samples: 8, k: 2}
closed_loop: {delays: [3], episodes: 2, K: 4, pr_every_delay: [rfd], ablation_delay: 3}
latency: {ks: [1, 4], repeats: 2, warmup: 1}
methods:
  alignment: [ttrtc, rfd]
  closed_loop: [rfd]                # sync, RFD and RFD + PR: every kind of closed-loop stage
  latency: rfd
  baselines: [bid, a2c2_rfd]       # BID over the VLA, A2C2 over RFD: both rules on SmolVLA (each stage ~45 s here)
bid: {K: [4]}
a2c2: {steps: 4, batch_size: 8, hidden: [16], observation_key: observation.state}   # the head reads LeRobot's state
