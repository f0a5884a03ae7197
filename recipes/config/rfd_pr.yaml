# The main job: the paper's analysis end to end on the embedded env (tier: rfd_torchrl/tasks/embedded).
#   python recipes/rfd_pr.py                      # default run (15-20 min on a quiet 2-core machine)
#   python recipes/rfd_pr.py size=smoke           # reduced sizes for CI (~2 min)
#   python recipes/rfd_pr.py env.non_markovian=false   # control: Markovian demonstrator
#   python recipes/rfd_pr.py env.events=false          # control: no handoff-time events
# Shared settings (chunk, policy, sampling, delays, methods, latency, the resolver's widths, learning
# rates) are the groups of common/; this file holds the embedded tier's own, size/ the sizes.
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
  - size: default                 # after _self_: a size file may also shorten the method lists

out_root: outputs/rfd_pr          # stage cache, reports and hydra's run folder; one folder per variant
threads: 2                        # torch threads of the main process
workers: 2                        # processes for independent stages (1 thread each; 1 = sequential)

env:                              # EmbeddedEnvConfig fields (the benchmark's parameters are fixed)
  non_markovian: true
  events: true

recording:                        # how demonstrations are recorded (docs/embedded_env.md, "The fix")
  late_lag: 9                     # after each event, 1..9 steps of the stale route are executed ...
  late_prob: 1.0                  # ... (for this share of events) while the demonstrator's reaction is recorded

policy:
  features: relative              # the encoder reads RelativeFeatures (goal, hazard in the robot's frame); or raw

hydra:
  help:
    app_name: rfd_pr
    template: |-
      recipes/rfd_pr.py: the paper's analysis end to end on the embedded env (rfd_torchrl/tasks/embedded).
      Stages: demonstrations, base policy ("VLA"), teacher banks, TT-RTC / TSS / RFD students, resolver,
      alignment at o+, closed loop versus delay (K = 1 and K proposals + PR), latency; then report.md and
      results.json under out_root/<variant>/ (every stage cached: a rerun skips finished stages).

      Sizes (size=...):
        default   the paper's analysis at this library's scale (~24 min on 2 CPU cores)
        smoke     every stage end to end at reduced sizes (~2 min; CI); the numbers are not evidence
        tiny      the smallest sizes that run every kind of stage (~1 min; tests); the numbers mean nothing

      Controls: env.non_markovian=false (Markovian demonstrator), env.events=false (no events).
      Any key below can be overridden (key=value); an unknown or misspelt key is an error.

      == Config ==
      $CONFIG
