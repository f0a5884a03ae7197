# The main job on RoboMimic tasks in robosuite (MuJoCo), low-dimensional observations, CPU
# (tier: rfd_torchrl/tasks/robomimic).
#   python recipes/rfd_pr_robomimic.py                       # default run: Lift and Square (52-60 min measured, 2 cores)
#   python recipes/rfd_pr_robomimic.py size=smoke            # reduced sizes (CI; 75 s measured)
#   python recipes/rfd_pr_robomimic.py size=paper            # the delay grid at the pre-registered size (hours)
#   python recipes/rfd_pr_robomimic.py tasks=[Lift]          # one task
#   python recipes/rfd_pr_robomimic.py env.events=false      # control: no handoff-time events
#   python recipes/rfd_pr_robomimic.py env.non_markovian=false   # control: demonstrator without its route latent
#   python recipes/rfd_pr_robomimic.py dataset=path/to/low_dim.hdf5   # a downloaded RoboMimic dataset
# The env parameters below (max_steps, event_prob) were fixed from the scripted demonstrator
# alone (benchmarks/robosuite_demonstrators.py, docs/robomimic.md) before any learned method ran.
# Shared settings are the groups of ../common/; this file holds the tier's own, size/ the sizes.
defaults:
  - /common/run@_global_
  - /common/hydra@hydra
  - /common/chunk@chunk
  - /common/policy@policy
  - /common/sampling@sampling
  - /common/delays@delays
  - /common/methods@methods
  - /common/latency@latency
  - /common/resolver@resolver
  - /common/baselines@_global_
  - /common/optim@_global_
  - _self_
  - size: default                   # after _self_: a size file may also shorten tasks and methods

out_root: outputs/rfd_pr_robomimic  # <out_root>/<variant>/<task>/ per task; stage cache, reports, hydra's run folder
threads: 1                          # torch threads of the main process (simulation is single-threaded)
workers: 2                          # processes for independent stages (both tasks share them)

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
  # control: delta | absolute (the arms' action space); policy: {...}, demos: {...} and base: {...} are merged
  # over the sections of the same name for that task only (OmegaConf.merge; checked like the rest)
max_envs: 16                        # simulators built at once per stage (~140 MB each)

hydra:
  help:
    app_name: rfd_pr_robomimic
    template: |-
      recipes/rfd_pr_robomimic.py: the main job on RoboMimic tasks in robosuite (rfd_torchrl/tasks/robomimic),
      low-dimensional observations, on a CPU: the same stages as recipes/rfd_pr.py per task, every task's
      stages in one set of worker processes; out_root/<variant>/<task>/{results.json,report.md} and an
      index report.md in out_root/<variant>/.

      Sizes (size=...):
        default   Lift and NutAssemblySquare (52-60 min measured on 2 CPU cores)
        smoke     Lift only, every kind of stage through the real simulator (~75 s measured; CI); not evidence
        paper     Lift and Square over the delay grid d = 5..10, PR at every delay for the pre-registered
                  comparisons, episodes per cell from a power computation (hours; resumable)

      tasks=[Lift] runs one task; dataset=path/to/low_dim.hdf5 a downloaded RoboMimic file.
      Controls: env.non_markovian=false, env.events=false.
      Any key below can be overridden (key=value); an unknown or misspelt key is an error.

      == Config ==
      $CONFIG
