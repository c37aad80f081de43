"""TensorDict-native flow-matching building blocks (paper coordinate: ``t = 0`` is noise).

Imports torch, tensordict and torchrl only.
"""

from torchrl_flowvla.components import keys
from torchrl_flowvla.components.diagnostics import (
    gaussian_mixture_velocity_loss,
    mixture_trace_variance,
    mixture_velocity_variance,
    velocity_profile,
)
from torchrl_flowvla.components.encoders import ConvImageEncoder
from torchrl_flowvla.components.heads import (
    MLPVelocityHead,
    SinusoidalTimeEmbedding,
    TransformerVelocityHead,
)
from torchrl_flowvla.components.losses import FlowMatchingLoss, TokenFlowMatchingLoss
from torchrl_flowvla.components.paths import LinearPath, expand_time
from torchrl_flowvla.components.samplers import EulerSampler, check_flow_steps
from torchrl_flowvla.components.time_samplers import (
    TIME_SAMPLERS,
    BetaTime,
    LogitNormalTime,
    OpenPITime,
    PureNoiseTime,
    ShiftedTime,
    TimeSampler,
    UniformTime,
    from_openpi_time,
    make_time_sampler,
    to_openpi_time,
)
from torchrl_flowvla.components.tokens import TokenEmbedding

__all__ = [
    "keys",
    "TimeSampler",
    "UniformTime",
    "BetaTime",
    "ShiftedTime",
    "LogitNormalTime",
    "PureNoiseTime",
    "OpenPITime",
    "TIME_SAMPLERS",
    "make_time_sampler",
    "to_openpi_time",
    "from_openpi_time",
    "LinearPath",
    "expand_time",
    "EulerSampler",
    "check_flow_steps",
    "FlowMatchingLoss",
    "velocity_profile",
    "mixture_trace_variance",
    "mixture_velocity_variance",
    "gaussian_mixture_velocity_loss",
    "MLPVelocityHead",
    "SinusoidalTimeEmbedding",
    "TransformerVelocityHead",
    "ConvImageEncoder",
    "TokenEmbedding",
    "TokenFlowMatchingLoss",
]
