# @package _global_
# The appendix table as it stands (d_model 256, 4 layers, 50 epochs, batch 128): for a GPU.
