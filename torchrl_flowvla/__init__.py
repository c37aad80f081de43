"""torchrl_flowvla: flow-matching action policies for TorchRL.

Paper coordinate throughout: flow time ``t = 0`` is noise and ``t = 1`` is data.
"""

__version__ = "0.1.0"
