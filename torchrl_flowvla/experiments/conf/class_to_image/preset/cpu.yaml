# @package _global_
# The defaults: a few minutes per schedule on a 2-core CPU.
