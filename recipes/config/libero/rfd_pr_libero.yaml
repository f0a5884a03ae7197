# The paper's LIBERO experiment on SmolVLA (docs/libero.md; tier: rfd_torchrl/tasks/libero).
#   python recipes/rfd_pr_libero.py                  # full protocol: a GPU and the hub (or pre-downloaded ids)
#   python recipes/rfd_pr_libero.py size=smoke       # offline, CPU, a few minutes: tiny random SmolVLA, recorded data
#   python recipes/rfd_pr_libero.py vla.checkpoint=/path/to/smolvla_libero dataset.root=/path/to/libero
#   python recipes/rfd_pr_libero.py vla.family=pi05 # π0.5 (lerobot/pi05_libero); with size=smoke a tiny π0.5
# Protocol (paper, appendix): the released SmolVLA LIBERO checkpoint is the VLA (no base
# training); RFD / TT-RTC (and TSS) fine-tune its action expert at lr 2.5e-5, batch 16, 25,000
# updates, across d in 0..20; the resolver trains at lr 1e-4, batch 256, 10,000 updates; the
# closed loop runs 40 tasks x 50 episodes from LIBERO's fixed initial states (the same for
# every method and delay) with s = 25 executed actions per chunk at d in {5, 10, 15, 20}.
# Shared settings are the groups of ../common/ (not the built-in backbone's policy, sampling and
# learning rates: the VLA is SmolVLA); this file holds the tier's own, size/ the sizes.
defaults:
  - /common/run@_global_
  - /common/hydra@hydra
  - /common/chunk@chunk
  - /common/delays@delays
  - /common/methods@methods
  - /common/latency@latency
  - /common/resolver@resolver
  - /common/baselines@_global_
  - _self_
  - size: default

out_root: outputs/rfd_pr_libero     # <out_root>/default/: stage cache, results.json, report.md; hydra's run folder
threads: 2                          # torch threads of the main process
workers: 1                          # processes for independent stages

vla:
  family: smolvla                   # smolvla | pi0 | pi05 (the adapter, and what env and data store for the instruction)
  checkpoint: null                  # hub id or local directory (LeRobot's layout); null: the family's released LIBERO
                                    # checkpoint (smolvla: HuggingFaceVLA/smolvla_libero, pi0: lerobot/pi0_libero_base,
                                    # pi05: lerobot/pi05_libero)
  tiny: null                        # smoke: {image_size, ...}: a random-weight tiny VLA of the family written locally
dataset:
  repo_id: HuggingFaceVLA/libero    # the LeRobotDataset the checkpoint was trained on
  root: null                        # a local copy (null: the hub, or its cache)
  record: null                      # smoke: {episodes, max_steps}: record it from the simulator instead

libero:
  suites: [libero_spatial, libero_object, libero_goal, libero_10]
  task_ids: null                    # {suite: [ids]}; null or a missing suite: every task (10 per suite)
  episodes_per_task: 50             # LIBERO's 50 fixed initial states per task
  image_size: 256                   # the checkpoint's camera resolution (checked against it)
  wrist: true                       # the second camera (observation.images.image2)
  settle_steps: 10                  # no-op steps after setting an initial state (objects settle)
  max_steps: {libero_spatial: 220, libero_object: 280, libero_goal: 300, libero_10: 520, libero_90: 400}
max_envs: 50                        # simulators built at once per evaluation wave

chunk:
  s: 25                             # executed actions per chunk: ours, never the checkpoint's n_action_steps (H: SmolVLA's 50)

demos: {episodes: null, num_envs: 1}    # every episode of the dataset
base: {}                            # nothing: the VLA is the released checkpoint
sampling: {}                        # uniform: LIBERO's human demonstrations have no recorded events
banks: {rfd_samples: 8, resolver_samples: 32, resolver_observations: 16384, batch_size: 64}
students: {steps: 25000, batch_size: 16, lr: 2.5e-5, warmup_steps: 1000, weight_decay: 1.0e-10, grad_clip: 10.0,
           final_lr_fraction: 0.1, checkpoint_every: 1000}
delays: {train_max: 20}
resolver: {steps: 10000, batch_size: 256, lr: 1.0e-4, warmup_steps: 500, weight_decay: 1.0e-4, grad_clip: 5.0,
           final_lr_fraction: 0.05, checkpoint_every: 500, validate_every: 500}
alignment: {delays: [5, 10, 15, 20], states: 64, rollout_states: 64, samples: 128, k: 5}
a2c2: {observation_key: observation.state}   # the head reads LeRobot's 8-dim state (the cameras are the VLA's)
closed_loop: {delays: [5, 10, 15, 20], episodes: 2000, K: 32, pr_every_delay: [rfd], ablation_delay: 10}

hydra:
  help:
    app_name: rfd_pr_libero
    template: |-
      recipes/rfd_pr_libero.py: the paper's LIBERO experiment (rfd_torchrl/tasks/libero): SmolVLA's released
      LIBERO checkpoint as the VLA; TT-RTC, TSS and RFD fine-tune its action expert; resolver, alignment,
      closed loop over the suites' tasks x initial states, latency; out_root/default/{results.json,report.md}.

      Sizes (size=...):
        default   the paper's protocol: 40 tasks x 50 initial states, 25,000 student updates (a GPU, many hours)
        smoke     offline on a CPU: a tiny random-weight SmolVLA, a small dataset recorded from the simulator,
                  two libero_goal tasks, every stage end to end (a few minutes; CI); not evidence

      vla.checkpoint=<dir> dataset.root=<dir> use local copies of the checkpoint and its LeRobotDataset.
      Any key below can be overridden (key=value); an unknown or misspelt key is an error.

      == Config ==
      $CONFIG
