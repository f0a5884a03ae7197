# @package _global_
# The full protocol: the sizes are the paper's (set in rfd_pr_libero.yaml).
