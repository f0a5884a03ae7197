# The main job on RoboMimic tasks in robosuite (MuJoCo), low-dimensional observations, CPU.
#   python recipes/rfd_pr_robomimic.py                       # default run: Lift and Square (52 min measured, 2 cores)
#   python recipes/rfd_pr_robomimic.py size=smoke            # reduced sizes (CI; 75 s measured)
#   python recipes/rfd_pr_robomimic.py tasks=[Lift]          # one task
#   python recipes/rfd_pr_robomimic.py env.events=false      # control: no handoff-time events
#   python recipes/rfd_pr_robomimic.py env.non_markovian=false   # control: demonstrator without its route latent
#   python recipes/rfd_pr_robomimic.py dataset=path/to/low_dim.hdf5   # a downloaded RoboMimic dataset
# The env parameters below (max_steps, event_prob) were fixed from the scripted demonstrator
# alone (benchmarks/robosuite_demonstrators.py, docs/robomimic.md) before any learned method ran.
defaults:
  - _self_
  - size: default                   # after _self_: a size file may also shorten tasks and methods

seed: 0
out_root: outputs/rfd_pr_robomimic  # <out_root>/<variant>/<task>/ per task; stage cache and reports
progress: true
threads: 1                          # torch threads of the main process (simulation is single-threaded)
workers: 2                          # processes for independent stages (both tasks share them)
eval_workers: 1                     # processes simulating each evaluation's envs (docs/scale.md; same episodes)

tasks: [Lift, NutAssemblySquare]
dataset: null                       # a RoboMimic HDF5 file: its task, demos and env instead of the scripted ones

env:                                # the control switches (shared by the tasks)
  non_markovian: true
  events: true

robomimic:                          # per-task env settings (fixed from the demonstrator, see above)
  Lift: {max_steps: 200, event_prob: 1.0, miss_width: 0.03}
  NutAssemblySquare: {max_steps: 250, event_prob: 0.75, features: square,   # policy features: tasks/robomimic/features.py
                      control: absolute, policy: {patch: 1},   # goal-pose actions, one token per action (docs/robomimic.md)
                      demos: {episodes: 128},  # twice Lift's demonstrations (docs/robomimic.md)
                      base: {event_cut: true}}   # the VLA's chunks end at the demonstrations' events (docs/robomimic.md)
  # a task may also set recording: {late_lag: 9, late_prob: 1.0} (late-reaction demonstrations, docs/robomimic.md);
  # control: delta | absolute (the arms' action space); policy: {...}, demos: {...} and base: {...} (overrides of policy:, demos: and base:)
max_envs: 16                        # simulators built at once per stage (~140 MB each)

chunk:
  H: 50                             # chunk length (paper, RoboMimic)
  s: 10                             # actions executed per chunk
  N: 10                             # Euler steps

policy:                             # MixerFlowPolicy on the raw low-dim observation
  width: 64
  depth: 3
  patch: 5
  time_dim: 16

sampling:                           # the same for the base policy and every student
  event_window: 20
  event_boost: 4.0

delays:
  train_max: 10                     # students train across d in 0..10
  law: uniform

methods:
  alignment: [rtc, ttrtc, paint, tss, rfd]
  closed_loop: [naive, rtc, ttrtc, paint, rfd]
  latency: rfd
