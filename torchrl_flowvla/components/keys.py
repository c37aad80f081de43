"""TensorDict keys used by the flow-matching components.

Observation and action keys follow TorchRL's canonical VLA schema
(:mod:`torchrl.data.vla.schema`); the flow internals live under ``"flow"``.
"""

from __future__ import annotations

FLOW_TIME = "flow_time"  # t, shape [*B], paper coordinate (t=0 noise, t=1 data)
CONDITION = "condition"  # encoder output: [*B, D] vector or [*B, N, D] tokens
NOISE = ("flow", "x0")  # x0 ~ N(0, I), shape [*B, *event]
SAMPLE = ("flow", "x_t")  # x_t = t x1 + (1 - t) x0, shape [*B, *event]
VELOCITY = ("flow", "velocity")  # v_theta(x_t, t, c), shape [*B, *event]
TRAJECTORY = ("flow", "trajectory")  # Euler states, shape [*B, fs + 1, *event]
ACTION_IS_PAD = "action_is_pad"  # [*B, H], True where the chunk is padded
