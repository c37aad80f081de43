"""Conditional flow-matching loss as a TorchRL :class:`~torchrl.objectives.LossModule`.

Paper coordinate: ``t = 0`` is noise. For a target ``x1`` (``[*B, *event]``), the loss draws
``t ~ p(t)`` (``[*B]``) from a time sampler and ``x0 ~ N(0, I)``, forms
``x_t = t x1 + (1 - t) x0`` and regresses the network's velocity on ``x1 - x0``.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase, TensorDictParams
from tensordict.nn import TensorDictModuleBase, TensorDictSequential
from tensordict.utils import NestedKey
from torchrl.objectives.common import LossModule

from torchrl_flowvla.components.keys import ACTION_IS_PAD, FLOW_TIME, NOISE, SAMPLE, VELOCITY
from torchrl_flowvla.components.paths import LinearPath
from torchrl_flowvla.components.time_samplers import TimeSampler, make_time_sampler

__all__ = ["FlowMatchingLoss", "TokenFlowMatchingLoss", "check_loss_mask"]


def _time_stats(t: torch.Tensor) -> dict[str, torch.Tensor]:
    """Detached ``flow_time_{mean,std,min,max}`` of the sampled times, for logging."""
    t = t.detach()
    std = t.std() if t.numel() > 1 else torch.zeros((), device=t.device)
    return {
        "flow_time_mean": t.mean(),
        "flow_time_std": std,
        "flow_time_min": t.min(),
        "flow_time_max": t.max(),
    }


def check_loss_mask(loss_mask) -> torch.Tensor:
    """Validates a per-dimension loss mask: 1-D, finite, values in ``[0, 1]``, one dim > 0.

    Returns it as a float tensor (1 = supervised, 0 = ignored, fractions = soft weights).
    """
    if isinstance(loss_mask, str | bytes) or not (
        isinstance(loss_mask, torch.Tensor) or isinstance(loss_mask, Sequence)
    ):
        raise TypeError(
            "loss_mask must be a tensor or a sequence of bools/numbers over the target's last "
            f"dim, got {type(loss_mask).__name__} {loss_mask!r}"
        )
    try:
        mask = torch.as_tensor(loss_mask)
    except (TypeError, ValueError, RuntimeError) as err:
        raise TypeError(f"loss_mask must be numeric, got {loss_mask!r} ({err})") from None
    if mask.ndim != 1 or mask.numel() == 0:
        raise ValueError(
            f"loss_mask must be a non-empty 1-D mask over the target's last dim, "
            f"got shape {tuple(mask.shape)}"
        )
    if mask.is_complex():
        raise TypeError(f"loss_mask must be bool or real, got dtype {mask.dtype}")
    mask = mask.double()
    if not torch.isfinite(mask).all() or (mask < 0).any() or (mask > 1).any():
        raise ValueError(
            f"loss_mask values must be finite and in [0, 1] (1 = supervised), got {mask.tolist()}"
        )
    if not (mask > 0).any():
        raise ValueError(
            f"loss_mask supervises no dimension (all zero): {mask.tolist()}; "
            "at least one entry must be > 0"
        )
    return mask.float()


class FlowMatchingLoss(LossModule):
    """v-MSE flow-matching loss with any time schedule, a per-dimension mask and ``action_is_pad``.

    Args:
        velocity_network: TensorDict module reading ``sample`` (``x_t``), ``time`` (``t``) and
            condition entries; writing ``velocity``, all ``[*B, *event]`` except ``t`` (``[*B]``).
        time_sampler: a :class:`TimeSampler` or a config for :func:`make_time_sampler`.

    Keyword Args:
        condition_encoder: optional TensorDict module run before the velocity network.
        loss_mask: optional per-dimension mask over the target's LAST dim (``True``/1 = supervised),
            e.g. the 7 physical dims of a 32-dim padded action.
        reduction: ``"mean"`` (over supervised elements), ``"sum"``, or ``"none"``
            (masked per-element squared errors, ``[*B, *event]``).
        use_pad_mask: honour the ``pad_mask`` entry where present (default True). pi0-style
            training that supervises padded steps passes False.
        generator: optional ``torch.Generator`` for ``t`` and ``x0``.

    Keys (``set_keys``): ``target`` (default ``"action"``), ``pad_mask`` (default
    ``"action_is_pad"``, ``[*B, H]``, True = padded, ignored where absent), ``sample``,
    ``time``, ``noise``, ``velocity``.

    Returns a tensordict with ``loss_flow`` and detached ``flow_time_{mean,std,min,max}``.
    """

    @dataclass
    class _AcceptedKeys:
        target: NestedKey = "action"
        pad_mask: NestedKey = ACTION_IS_PAD
        sample: NestedKey = SAMPLE
        time: NestedKey = FLOW_TIME
        noise: NestedKey = NOISE
        velocity: NestedKey = VELOCITY

    default_keys = _AcceptedKeys
    tensor_keys: _AcceptedKeys
    flow_network: TensorDictModuleBase
    flow_network_params: TensorDictParams
    target_flow_network_params: TensorDictParams

    def __init__(
        self,
        velocity_network: TensorDictModuleBase,
        time_sampler: TimeSampler | str | Mapping = "uniform",
        *,
        condition_encoder: TensorDictModuleBase | None = None,
        loss_mask: torch.Tensor | Sequence[bool] | None = None,
        reduction: str = "mean",
        use_pad_mask: bool = True,
        generator: torch.Generator | None = None,
    ) -> None:
        if reduction not in ("mean", "sum", "none"):
            raise ValueError(f"reduction must be 'mean', 'sum' or 'none', got {reduction!r}")
        super().__init__()
        self._in_keys = None
        network = (
            velocity_network
            if condition_encoder is None
            else TensorDictSequential(condition_encoder, velocity_network)
        )
        self.convert_to_functional(network, "flow_network")
        self.time_sampler = make_time_sampler(time_sampler)
        loss_mask = None if loss_mask is None else check_loss_mask(loss_mask)
        self.register_buffer("loss_mask", loss_mask)
        self.reduction = reduction
        self.use_pad_mask = use_pad_mask
        self.generator = generator
        self.path = LinearPath()

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        pass

    @property
    def in_keys(self):
        if self._in_keys is None:
            flow = {self.tensor_keys.sample, self.tensor_keys.time, self.tensor_keys.velocity}
            keys = [self.tensor_keys.target]
            keys += [k for k in self.flow_network.in_keys if k not in flow]
            if self.use_pad_mask:
                keys.append(self.tensor_keys.pad_mask)
            self._in_keys = list(dict.fromkeys(keys))
        return self._in_keys

    @in_keys.setter
    def in_keys(self, values):
        self._in_keys = values

    @property
    def out_keys(self):
        return ["loss_flow", "flow_time_mean", "flow_time_std", "flow_time_min", "flow_time_max"]

    def set_keys(self, **kwargs) -> None:
        super().set_keys(**kwargs)
        self._in_keys = None

    # -- pieces (reused by the diagnostics and by losses that extend this one) --------------------
    def prepare(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Hook run before :meth:`predict`: builds whatever the target needs (identity here)."""
        return tensordict

    def predict(
        self, tensordict: TensorDictBase, t: torch.Tensor, x0: torch.Tensor | None = None
    ) -> TensorDictBase:
        """Runs the network at time ``t`` (``[*B]``) and returns a work tensordict holding
        ``noise`` (x0), ``sample`` (x_t), ``time`` (t) and ``velocity``, all under the set keys."""
        keys = self.tensor_keys
        x1 = self.masked_target(tensordict)
        if x0 is None:
            x0 = self.sample_noise(x1)
        t = t.to(device=x1.device, dtype=x1.dtype)
        work = tensordict.select(*self.in_keys, strict=False)
        work.set(keys.noise, x0)
        work.set(keys.time, t)
        work.set(keys.sample, self.path.interpolate(x0, x1, t))
        with self.flow_network_params.to_module(self.flow_network):
            work = self.flow_network(work)
        return work

    def get_target(self, tensordict: TensorDictBase) -> torch.Tensor:
        """The target ``x1`` (``[*B, *event]``, floating point), checked before any work."""
        key = self.tensor_keys.target
        x1 = tensordict.get(key, None)
        if x1 is None:
            present = sorted(str(k) for k in tensordict.keys(include_nested=True, leaves_only=True))
            raise ValueError(
                f"the flow-matching target {key!r} is missing from the tensordict; keys present: "
                f"{present}. Set another key with loss.set_keys(target=...)"
            )
        if not isinstance(x1, torch.Tensor) or not x1.is_floating_point():
            dtype = getattr(x1, "dtype", type(x1).__name__)
            raise TypeError(
                f"the flow-matching target {key!r} must be a floating-point tensor, got {dtype}; "
                "cast it (e.g. .float()) or embed discrete tokens first"
            )
        batch = tensordict.batch_size
        if x1.shape[: len(batch)] != batch or x1.ndim == len(batch):
            raise ValueError(
                f"target {key!r} has shape {tuple(x1.shape)}; expected [*batch, *event] "
                f"with batch {tuple(batch)}"
            )
        return x1

    def masked_target(self, tensordict: TensorDictBase) -> torch.Tensor:
        """The target with every masked element (``loss_mask`` 0 or padded step) set to 0.

        Padded chunk steps past an episode's end may hold anything, NaN included; zeroing them
        with ``torch.where`` before ``x_t`` and the square keeps the loss and gradients finite.
        """
        x1 = self.get_target(tensordict)
        weight = self.element_weights(tensordict, x1)
        return x1 if weight is None else torch.where(weight > 0, x1, torch.zeros_like(x1))

    def sample_noise(self, x1: torch.Tensor) -> torch.Tensor:
        """Draws ``x0 ~ N(0, I)`` shaped like the target ``x1`` (``[*B, *event]``)."""
        return torch.randn(x1.shape, generator=self.generator, device=x1.device, dtype=x1.dtype)

    def sample_time(self, tensordict: TensorDictBase) -> torch.Tensor:
        """Draws ``t`` of shape ``tensordict.batch_size`` from the time sampler."""
        target = self.get_target(tensordict)
        return self.time_sampler.sample(
            tensordict.batch_size,
            generator=self.generator,
            device=target.device,
            dtype=target.dtype,
        )

    def element_weights(
        self, tensordict: TensorDictBase, target: torch.Tensor
    ) -> torch.Tensor | None:
        """Weights ``[*B, *event]`` (1 = supervised) from ``loss_mask`` and the pad mask, or None."""
        weight = None
        if self.loss_mask is not None:
            if self.loss_mask.shape[0] != target.shape[-1]:
                raise ValueError(
                    f"loss_mask has {self.loss_mask.shape[0]} entries but the target's last dim "
                    f"is {target.shape[-1]} (target shape {tuple(target.shape)})"
                )
            weight = self.loss_mask.to(target.dtype).expand_as(target)
        pad_key = self.tensor_keys.pad_mask
        pad = tensordict.get(pad_key, None) if self.use_pad_mask else None
        if pad is not None:
            if pad.shape != target.shape[: pad.ndim]:
                raise ValueError(
                    f"pad mask {pad_key!r} has shape {tuple(pad.shape)}, which is not a prefix of "
                    f"the target shape {tuple(target.shape)}"
                )
            keep = (
                (~pad.bool()).to(target.dtype).reshape(*pad.shape, *[1] * (target.ndim - pad.ndim))
            )
            weight = keep.expand_as(target) if weight is None else weight * keep
        return weight

    def squared_error(
        self, tensordict: TensorDictBase, work: TensorDictBase
    ) -> tuple[torch.Tensor, torch.Tensor | None]:
        """``(v - (x1 - x0))^2`` times the element weights (``[*B, *event]``), and the weights."""
        keys = self.tensor_keys
        x1 = self.get_target(tensordict)
        weight = self.element_weights(tensordict, x1)
        if weight is not None:  # masked entries may hold anything (NaN): zero them first
            x1 = torch.where(weight > 0, x1, torch.zeros_like(x1))
        target_v = self.path.target_velocity(work.get(keys.noise), x1)
        se = (work.get(keys.velocity) - target_v).pow(2)
        return (se, None) if weight is None else (se * weight, weight)

    def reduce(self, se: torch.Tensor, weight: torch.Tensor | None) -> torch.Tensor:
        """Applies ``reduction``: ``"mean"`` over supervised elements, ``"sum"`` or ``"none"``."""
        if self.reduction == "none":
            return se
        if self.reduction == "sum":
            return se.sum()
        if weight is None:
            return se.sum() / se.numel()
        return se.sum() / weight.sum().clamp_min(1e-12)  # all masked: 0 / tiny = 0

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        tensordict = self.prepare(tensordict)
        t = self.sample_time(tensordict)
        work = self.predict(tensordict, t)
        se, weight = self.squared_error(tensordict, work)
        terms = {"loss_flow": self.reduce(se, weight), **self.extra_terms(tensordict, work, t)}
        return TensorDict({**terms, **_time_stats(t)}, batch_size=[])

    def extra_terms(
        self, tensordict: TensorDictBase, work: TensorDictBase, t: torch.Tensor
    ) -> dict[str, torch.Tensor]:
        """Hook: more output entries from the prepared batch, the network's ``work`` and
        ``t`` (``loss_*`` ones are summed by the Trainer); none here."""
        return {}


class TokenFlowMatchingLoss(FlowMatchingLoss):
    """Flow matching on learned token embeddings plus ``ce_weight * CE`` on ``x1_hat``.

    The target ``x1 = embedding(tokens)`` (``[*B, L, d]``) is built inside the loss, so the
    embedding table is learned. At the sampled ``t`` (paper coordinate), the clean-target
    estimate ``x1_hat = x_t + (1 - t) v`` is read through ``embedding.logits`` and scored by
    cross-entropy against ``tokens``. Returns ``loss_flow``, ``loss_ce`` (already weighted),
    the unweighted ``ce`` and the ``flow_time`` statistics.

    Keys: those of :class:`FlowMatchingLoss` plus ``tokens`` (default ``"tokens"``); the
    target key (default ``("flow", "x1")``) is where the embedded target is written.
    """

    @dataclass
    class _AcceptedKeys(FlowMatchingLoss._AcceptedKeys):
        target: NestedKey = ("flow", "x1")
        tokens: NestedKey = "tokens"

    default_keys = _AcceptedKeys

    def __init__(
        self, velocity_network, embedding, time_sampler="uniform", *, ce_weight=2.0, **kwargs
    ):
        super().__init__(velocity_network, time_sampler, **kwargs)
        if ce_weight < 0:
            raise ValueError(f"ce_weight must be >= 0, got ce_weight={ce_weight!r}")
        self.embedding = embedding
        self.ce_weight = float(ce_weight)

    @property
    def in_keys(self):
        keys = [k for k in super().in_keys if k != self.tensor_keys.target]
        return list(dict.fromkeys([self.tensor_keys.tokens, *keys]))

    @in_keys.setter
    def in_keys(self, values):
        self._in_keys = values

    @property
    def out_keys(self):
        return ["loss_flow", "loss_ce", "ce", *super().out_keys[1:]]

    def prepare(self, tensordict: TensorDictBase) -> TensorDictBase:
        """A shallow copy of ``tensordict`` with ``x1 = embedding(tokens)`` at the target key."""
        tokens = tensordict.get(self.tensor_keys.tokens, None)
        if tokens is None:
            raise ValueError(
                f"the token target {self.tensor_keys.tokens!r} is missing from the tensordict; "
                f"keys present: {sorted(str(k) for k in tensordict.keys(True, True))}"
            )
        if tokens.is_floating_point():
            raise TypeError(
                f"tokens {self.tensor_keys.tokens!r} must be integer ids, got {tokens.dtype}"
            )
        out = tensordict.copy()
        out.set(self.tensor_keys.target, self.embedding(tokens))
        return out

    def extra_terms(self, tensordict, work, t) -> dict[str, torch.Tensor]:
        keys = self.tensor_keys
        x1_hat = self.path.x1_hat(work.get(keys.sample), work.get(keys.velocity), t)
        logits = self.embedding.logits(x1_hat)
        ce = torch.nn.functional.cross_entropy(
            logits.flatten(0, -2), tensordict.get(keys.tokens).flatten()
        )
        return {"loss_ce": self.ce_weight * ce, "ce": ce.detach()}
