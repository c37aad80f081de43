"""Flow-matching VLA policies: :class:`FlowVLAConfig`, :class:`FlowVLAPolicy`, :func:`make_actor`."""

from torchrl_flowvla.policies.actor import actor_transforms, make_actor
from torchrl_flowvla.policies.checkpoint import load_policy
from torchrl_flowvla.policies.config import CAMERA_KEYS, COMPONENTS, FlowVLAConfig
from torchrl_flowvla.policies.flow_vla import FlowVLAPolicy
from torchrl_flowvla.policies.loss import FlowVLALoss
from torchrl_flowvla.policies.modules import SchemaError

__all__ = [
    "CAMERA_KEYS",
    "COMPONENTS",
    "FlowVLAConfig",
    "FlowVLALoss",
    "FlowVLAPolicy",
    "SchemaError",
    "actor_transforms",
    "load_policy",
    "make_actor",
]
