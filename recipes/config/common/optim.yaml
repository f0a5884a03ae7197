# @package _global_
# Learning rates of the built-in backbone's training stages (the size files give steps, batches and warm-up).
base: {lr: 1.0e-3}
students: {lr: 5.0e-4, fused: true}
resolver: {lr: 3.0e-4, fused: true}
