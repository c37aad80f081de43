"""Euler decoding of a conditional flow, in the paper's coordinate (``t = 0`` is noise).

``fs`` equal steps integrate ``dx/dt = v(x, t, c)`` from ``t = 0`` to ``t = 1``:
``x_{k+1} = x_k + v(x_k, k/fs, c) / fs``. With ``fs = 1`` this is ``x1_hat = x0 + v(x0, 0, c)``.
The condition ``c`` is computed once per call and reused on every step.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey

from torchrl_flowvla._checks import is_int
from torchrl_flowvla.components.keys import FLOW_TIME, NOISE, SAMPLE, TRAJECTORY, VELOCITY

__all__ = ["EulerSampler", "check_event_shape", "check_flow_steps"]


def check_flow_steps(fs) -> int:
    """Validates a number of Euler steps: an integer ``>= 1``."""
    if not is_int(fs) or fs < 1:
        raise ValueError(f"fs (flow steps) must be an integer >= 1, got fs={fs!r}")
    return int(fs)


def check_noise_scale(noise_scale) -> float:
    """Validates a decoding temperature: a finite real number ``>= 0`` (``x0 ~ N(0, s^2 I)``;
    1 is the paper's ``N(0, I)``, 0 decodes deterministically from ``x0 = 0``)."""
    if isinstance(noise_scale, bool) or not isinstance(noise_scale, int | float):
        raise ValueError(f"noise_scale must be a real number >= 0, got {noise_scale!r}")
    if not math.isfinite(noise_scale) or noise_scale < 0:
        raise ValueError(f"noise_scale must be a finite number >= 0, got {noise_scale!r}")
    return float(noise_scale)


def check_event_shape(event_shape) -> torch.Size:
    """Validates the shape of one target: a non-empty sequence of integers ``>= 1``."""
    if is_int(event_shape):
        event_shape = (event_shape,)
    if isinstance(event_shape, str | bytes) or not isinstance(event_shape, Sequence):
        raise TypeError(f"event_shape must be a sequence of ints, got {event_shape!r}")
    if len(event_shape) == 0 or any(not is_int(d) or d < 1 for d in event_shape):
        raise ValueError(
            f"event_shape must be a non-empty sequence of integers >= 1, got {tuple(event_shape)!r}"
        )
    return torch.Size(int(d) for d in event_shape)


def _as_list(keys) -> list:
    return list(keys) if keys is not None else []


class EulerSampler(TensorDictModuleBase):
    """Decodes ``x1`` from noise with ``fs`` Euler steps from ``t = 0`` (noise) to ``t = 1`` (data).

    Args:
        velocity_network: a TensorDict module reading ``sample_key`` (``x_t``, ``[*B, *event]``),
            ``time_key`` (``t``, ``[*B]``) and any condition entries, and writing
            ``velocity_key`` (``[*B, *event]``).
        event_shape: the shape of one target, e.g. ``(2,)`` or ``(H, action_dim)``.

    Keyword Args:
        condition_encoder: optional TensorDict module run ONCE per call before the steps
            (e.g. image/language -> ``"condition"`` tokens).
        fs: default number of Euler steps; each call may override it with ``fs=...``.
        noise_scale: the decoding temperature ``s``: the Euler loop starts from ``s * x0``
            (``x0`` drawn, or read at ``noise_key``); 1 (default) is ``x0 ~ N(0, I)``, 0 a
            deterministic decode. Each call may override it with ``noise_scale=...``.
        out_key: where the decoded ``x1`` is written. Default ``"action"``.
        sample_key, time_key, velocity_key, noise_key, trajectory_key: the flow keys.
            If ``noise_key`` is present in the input, it is used as ``x0`` (so several ``fs``
            can share one noise draw); otherwise ``x0 ~ N(0, I)`` is drawn from ``generator``.
        return_trajectory: default for writing the ``fs + 1`` states at ``trajectory_key``
            (``[*B, fs + 1, *event]``).
    """

    def __init__(
        self,
        velocity_network: TensorDictModuleBase,
        event_shape: Sequence[int],
        *,
        condition_encoder: TensorDictModuleBase | None = None,
        fs: int = 10,
        out_key: NestedKey = "action",
        sample_key: NestedKey = SAMPLE,
        time_key: NestedKey = FLOW_TIME,
        velocity_key: NestedKey = VELOCITY,
        noise_key: NestedKey = NOISE,
        trajectory_key: NestedKey = TRAJECTORY,
        return_trajectory: bool = False,
        dtype: torch.dtype | None = None,
        noise_scale: float = 1.0,
    ) -> None:
        super().__init__()
        for name, module in (
            ("velocity_network", velocity_network),
            ("condition_encoder", condition_encoder),
        ):
            if module is None and name == "condition_encoder":
                continue
            if not isinstance(module, TensorDictModuleBase):
                raise TypeError(
                    f"{name} must be a TensorDict module (e.g. a TensorDictModule wrapping an "
                    f"nn.Module), got {type(module).__name__}"
                )
        self.velocity_network = velocity_network
        self.condition_encoder = condition_encoder
        self.event_shape = check_event_shape(event_shape)
        self.fs = check_flow_steps(fs)
        self.noise_scale = check_noise_scale(noise_scale)
        self.sample_key, self.time_key = sample_key, time_key
        self.velocity_key, self.noise_key = velocity_key, noise_key
        self.out_key, self.trajectory_key = out_key, trajectory_key
        self.return_trajectory = return_trajectory
        self.dtype = dtype
        flow_keys = {sample_key, time_key, velocity_key}
        produced = set(_as_list(getattr(condition_encoder, "out_keys", None)))
        needed = _as_list(getattr(condition_encoder, "in_keys", None)) + [
            k for k in velocity_network.in_keys if k not in flow_keys and k not in produced
        ]
        self.in_keys = list(dict.fromkeys(needed))
        self.out_keys = [out_key] + ([trajectory_key] if return_trajectory else [])

    def forward(
        self,
        tensordict: TensorDictBase,
        *,
        fs: int | None = None,
        generator: torch.Generator | None = None,
        return_trajectory: bool | None = None,
        noise_scale: float | None = None,
    ) -> TensorDictBase:
        """Writes ``x1`` (``[*B, *event]``) at ``out_key``; the input's other entries are kept."""
        fs = self.fs if fs is None else check_flow_steps(fs)
        scale = self.noise_scale if noise_scale is None else check_noise_scale(noise_scale)
        return_trajectory = (
            self.return_trajectory if return_trajectory is None else return_trajectory
        )
        batch = tensordict.batch_size
        work = tensordict.select(*self.in_keys, strict=False)
        if self.condition_encoder is not None:
            work = self.condition_encoder(work)

        x = tensordict.get(self.noise_key, None)
        if x is None:
            dtype = self.dtype or torch.get_default_dtype()
            x = torch.randn(
                (*batch, *self.event_shape),
                generator=generator,
                device=tensordict.device,
                dtype=dtype,
            )
        elif x.shape != (*batch, *self.event_shape):
            raise ValueError(
                f"noise at {self.noise_key!r} has shape {tuple(x.shape)}, "
                f"expected {(*batch, *self.event_shape)}"
            )
        if scale != 1.0:  # the default path multiplies nothing: bit-identical to before
            x = x * scale
        states = [x] if return_trajectory else None
        dt = 1.0 / fs
        for k in range(fs):
            t = torch.full(batch, k * dt, device=x.device, dtype=x.dtype)
            work.set(self.sample_key, x)
            work.set(self.time_key, t)
            v = self.velocity_network(work).get(self.velocity_key, None)
            if k == 0 and (v is None or v.shape != x.shape):
                got = None if v is None else tuple(v.shape)
                raise ValueError(
                    f"the velocity network wrote {self.velocity_key!r} with shape {got}; "
                    f"expected {tuple(x.shape)} ([*batch, *event_shape])"
                )
            x = x + dt * v
            if states is not None:
                states.append(x)
        tensordict.set(self.out_key, x)
        if states is not None:
            tensordict.set(self.trajectory_key, torch.stack(states, dim=len(batch)))
        return tensordict
