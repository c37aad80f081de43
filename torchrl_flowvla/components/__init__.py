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
from torchrl_flowvla.components.samplers import EulerSampler, check_flow_steps, check_noise_scale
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
    schedule_spec,
    to_openpi_time,
)
from torchrl_flowvla.components.tokens import TokenEmbedding

__all__ = [
    "BetaTime",
    "check_flow_steps",
    "check_noise_scale",
    "ConvImageEncoder",
    "EulerSampler",
    "expand_time",
    "FlowMatchingLoss",
    "from_openpi_time",
    "gaussian_mixture_velocity_loss",
    "keys",
    "LinearPath",
    "LogitNormalTime",
    "make_time_sampler",
    "schedule_spec",
    "mixture_trace_variance",
    "mixture_velocity_variance",
    "MLPVelocityHead",
    "OpenPITime",
    "PureNoiseTime",
    "ShiftedTime",
    "SinusoidalTimeEmbedding",
    "TIME_SAMPLERS",
    "TimeSampler",
    "to_openpi_time",
    "TokenEmbedding",
    "TokenFlowMatchingLoss",
    "TransformerVelocityHead",
    "UniformTime",
    "velocity_profile",
]
