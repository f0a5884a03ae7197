# @package _global_
# What every recipe run has (a recipe's own file sets out_root, threads and workers).
seed: 0
progress: true
eval_workers: 1                   # processes simulating each evaluation's envs (docs/scale.md; same episodes)
plan: false                       # true: print each stage's work and estimated time, run nothing (docs/scale.md)
plan_ranks: [1]                   # the rank counts (torchrun) the plan estimates for
plan_costs: null                  # per-call costs for the plan: a JSON of CallCosts or bench_smolvla.py's output
