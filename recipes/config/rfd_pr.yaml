# The main job: the paper's analysis end to end on the embedded env.
#   python recipes/rfd_pr.py                      # default run (~24 min on this 2-core machine)
#   python recipes/rfd_pr.py size=smoke           # reduced sizes for CI (~2 min)
#   python recipes/rfd_pr.py env.non_markovian=false   # control: Markovian demonstrator
#   python recipes/rfd_pr.py env.events=false          # control: no handoff-time events
defaults:
  - size: default
  - _self_

seed: 0
out_root: outputs/rfd_pr          # stage cache and reports; one folder per variant
progress: true
threads: 2                        # torch threads of the main process
workers: 2                        # processes for independent stages (1 thread each; 1 = sequential)
eval_workers: 1                   # processes simulating each evaluation's envs (docs/scale.md; same episodes)

env:                              # EmbeddedEnvConfig fields (the benchmark's parameters are fixed)
  non_markovian: true
  events: true

recording:                        # how demonstrations are recorded (docs/embedded_env.md, "The fix")
  late_lag: 9                     # after each event, 1..9 steps of the stale route are executed ...
  late_prob: 1.0                  # ... (for this share of events) while the demonstrator's reaction is recorded

chunk:
  H: 50                           # chunk length
  s: 10                           # actions executed per chunk
  N: 10                           # Euler steps

policy:                           # MixerFlowPolicy (see benchmarks/bench_backbone.py)
  features: relative              # the encoder reads RelativeFeatures (goal, hazard in the robot's frame); or raw
  width: 64
  depth: 3
  patch: 5
  time_dim: 16

sampling:                         # the same for the base policy and every student (docs/embedded_env.md)
  event_window: 20                # steps after an event drawn 1 + event_boost times as often
  event_boost: 4.0

delays:
  train_max: 10                   # students train across d in 0..10
  law: uniform                    # or exponential (p(d) ~ exp(d_max - d))

methods:
  alignment: [rtc, ttrtc, paint, tss, rfd]
  closed_loop: [naive, rtc, ttrtc, paint, rfd]
  latency: rfd
