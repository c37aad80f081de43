# @package _global_
# The whole figure on a 2-core CPU in a few minutes (see README for the measured time).
train:
  seeds: [0, 1, 2]
  steps: 3000
