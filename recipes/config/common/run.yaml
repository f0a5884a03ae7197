# @package _global_
# What every recipe run has (a recipe's own file sets out_root, threads and workers).
seed: 0
progress: true
eval_workers: 1                   # processes simulating each evaluation's envs (docs/scale.md; same episodes)
