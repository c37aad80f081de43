"""``FlowVLALoss``: the flow-matching loss of a FlowVLAPolicy (normalized, padded chunks,
the physical-dims mask and the chunk-padding mask)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Protocol

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey

from torchrl_flowvla.components.losses import FlowMatchingLoss
from torchrl_flowvla.policies.modules import (
    ACTION_NORM,
    AUX_TARGET,
    CHUNK_KEY,
    TARGET_XY,
    TARGET_XY_SCALE,
    SchemaError,
)

__all__ = ["FlowVLALoss"]


class LossPolicy(Protocol):
    """What :class:`FlowVLALoss` reads of its policy (a
    :class:`~torchrl_flowvla.policies.flow_vla.FlowVLAPolicy`, which builds it): this module
    needs no import of the policy's, so the two do not import each other."""

    config: Any  # FlowVLAConfig

    def velocity_network(self) -> torch.nn.Module: ...

    def condition_encoder(self) -> torch.nn.Module: ...

    def compile_targets(self) -> list[torch.nn.Module]: ...

    def check_observation(self, tensordict: TensorDictBase) -> None: ...

    def normalize_chunk(self, chunk: torch.Tensor) -> torch.Tensor: ...


class FlowVLALoss(FlowMatchingLoss):
    """:class:`FlowMatchingLoss` for a :class:`FlowVLAPolicy`: the raw chunk
    ``("vla_action", "chunk")`` ``[B, H, action_dim]`` is normalized and zero-padded to
    ``model_action_dim`` inside the loss; ``loss_mask`` covers the physical dims unless
    ``config.supervise_padded``; ``action_is_pad`` masks chunk steps past an episode's end.

    With ``config.aux_target_weight > 0`` it also returns ``loss_target``: that weight times
    the MSE between the policy's target-position head and the batch's
    ``("privileged", "target_xy")`` (both scaled by ``TARGET_XY_SCALE``)."""

    @dataclass
    class _AcceptedKeys(FlowMatchingLoss._AcceptedKeys):
        target: NestedKey = ACTION_NORM
        action_chunk: NestedKey = CHUNK_KEY

    default_keys = _AcceptedKeys

    def __init__(self, policy: LossPolicy, time_sampler, **kwargs) -> None:
        cfg = policy.config
        mask = None
        if not cfg.supervise_padded and cfg.model_action_dim > cfg.action_dim:
            mask = [1.0] * cfg.action_dim + [0.0] * (cfg.model_action_dim - cfg.action_dim)
        super().__init__(
            policy.velocity_network(),
            time_sampler,
            condition_encoder=policy.condition_encoder(),
            loss_mask=mask,
            **kwargs,
        )
        self.__dict__["policy"] = policy  # not a submodule: its parameters are the network's

    def compile_targets(self) -> list[torch.nn.Module]:
        """The policy's tensor-only submodules (:meth:`FlowVLAPolicy.compile_targets`)."""
        return self.policy.compile_targets()

    def extra_terms(self, tensordict, work, t) -> dict[str, torch.Tensor]:
        """``loss_target`` (and the unweighted ``target_mse``) with ``aux_target_weight``."""
        weight = self.policy.config.aux_target_weight
        if not weight:
            return {}
        guess = work.get(AUX_TARGET)
        label = tensordict.get(TARGET_XY).to(guess.dtype) / TARGET_XY_SCALE
        mse = torch.nn.functional.mse_loss(guess, label)
        return {"loss_target": weight * mse, "target_mse": mse.detach()}

    @property
    def in_keys(self):
        keys = [k for k in super().in_keys if k != self.tensor_keys.target]
        if self.policy.config.aux_target_weight > 0:
            keys.append(TARGET_XY)
        return list(dict.fromkeys([self.tensor_keys.action_chunk, *keys]))

    @in_keys.setter
    def in_keys(self, values):
        self._in_keys = values

    def prepare(self, tensordict: TensorDictBase) -> TensorDictBase:
        chunk = tensordict.get(self.tensor_keys.action_chunk, None)
        if chunk is None:
            raise ValueError(
                f"the batch lacks the action chunk {self.tensor_keys.action_chunk!r}; keys: "
                f"{sorted(str(k) for k in tensordict.keys(True, True))}"
            )
        cfg = self.policy.config
        if tuple(chunk.shape[-2:]) != (cfg.H, cfg.action_dim):
            raise SchemaError(
                f"the batch's chunk is {tuple(chunk.shape[-2:])}; the policy expects "
                f"(H={cfg.H}, action_dim={cfg.action_dim})"
            )
        weight = cfg.aux_target_weight
        if weight and tensordict.get(TARGET_XY, None) is None:
            raise ValueError(
                f"aux_target_weight={weight} needs the batch's {TARGET_XY!r} (a tabletop "
                "loader built with privileged_targets=True)"
            )
        if tensordict.batch_dims != 1:
            tensordict = tensordict.reshape(-1)
        self.policy.check_observation(tensordict)
        out = tensordict.copy()
        out.set(self.tensor_keys.target, self.policy.normalize_chunk(chunk))
        return out
