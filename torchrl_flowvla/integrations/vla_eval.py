"""A vla-eval model server for :class:`FlowVLAPolicy` (vla-eval 0.8, the paper's harness).

vla-eval's LIBERO benchmark sends ``{"images": {"agentview": HWC, "wrist": HWC},
"task_description": str, "states": [8]}`` (``STATE_EEF_POS_AA_GRIP``: eef position,
axis-angle, two gripper joints). :class:`FlowVLAModelServer` maps that onto the policy's
canonical keys, decodes a chunk ``[H, action_dim]`` in ``fs`` Euler steps, and hands it to
vla-eval's :class:`PredictModelServer`, which buffers ``replan`` actions of it per session
(r in our notation). ``predict_batch`` answers concurrent sessions with one batched query.

Serve it with vla-eval's own runner::

    python -m torchrl_flowvla.integrations.vla_eval --args.checkpoint=runs/.../policy.pt \\
        --args.fs=1 --args.replan=10 --port 8000
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from vla_eval.model_servers.base import SessionContext
from vla_eval.model_servers.predict import PredictModelServer
from vla_eval.specs import (
    GRIPPER_CLOSE_POS,
    IMAGE_RGB,
    LANGUAGE,
    POSITION_DELTA,
    RAW,
    ROTATION_AA,
    STATE_EEF_POS_AA_GRIP,
    DimSpec,
)

from torchrl_flowvla._checks import is_int
from torchrl_flowvla.integrations.openpi import PolicyAdapter, RequestError
from torchrl_flowvla.policies import FlowVLAPolicy
from torchrl_flowvla.policies.checkpoint import load_policy
from torchrl_flowvla.policies.config import CAMERA_KEYS
from torchrl_flowvla.policies.modules import INSTRUCTION_KEY, STATE_KEY

__all__ = ["FlowVLAModelServer", "flatten_observation"]


def flatten_observation(obs: Mapping) -> dict:
    """vla-eval's nested observation -> flat keys (``images/agentview``, ``states``, ...)."""
    if not isinstance(obs, Mapping):
        raise RequestError(f"an observation is a dict, got {type(obs).__name__}")
    flat = {k: v for k, v in obs.items() if k != "images"}
    images = obs.get("images") or {}
    if not isinstance(images, Mapping):
        raise RequestError(f"'images' must map camera names to images, got {type(images).__name__}")
    flat.update({f"images/{name}": image for name, image in images.items()})
    if "states" not in flat and "state" in flat:  # LIBERO sends "states", others "state"
        flat["states"] = flat.pop("state")
    return flat


class FlowVLAModelServer(PredictModelServer):
    """vla-eval ``PredictModelServer`` around a FlowVLAPolicy.

    Args:
        checkpoint: a ``policy.pt`` or Trainer checkpoint (or pass ``policy``).

    Keyword Args:
        policy: an in-memory policy instead of ``checkpoint``.
        fs: Euler steps per query (default: the policy's).
        replan: actions executed per query, ``1 <= replan <= H`` (vla-eval's
            ``chunk_size``; default ``H``).
        image_key / wrist_key: vla-eval camera names of the policy's two cameras.
        resize: resize the benchmark's images (vla-eval LIBERO: 256x256) to the policy's
            ``image_size``; off by default, so a size mismatch is an error.
        seed: seeds the decoding noise.
        noise_scale: the decoding temperature (1: the paper's ``x0 ~ N(0, I)``; 0:
            deterministic chunks).
        device: where the policy runs.
        max_batch_size, max_wait_time, action_ensemble: vla-eval's batching and chunking.
    """

    def __init__(
        self,
        checkpoint: str | None = None,
        *,
        policy: FlowVLAPolicy | None = None,
        fs: int | None = None,
        replan: int | None = None,
        image_key: str = "agentview",
        wrist_key: str = "wrist",
        resize: bool = False,
        seed: int | None = 0,
        noise_scale: float = 1.0,
        device: str = "cpu",
        max_batch_size: int = 1,
        max_wait_time: float = 0.01,
        action_ensemble: str = "newest",
        **kwargs: Any,
    ) -> None:
        if (checkpoint is None) == (policy is None):
            raise ValueError("pass exactly one of checkpoint= and policy=")
        policy = load_policy(checkpoint, device) if policy is None else policy
        H = policy.config.H
        replan = H if replan is None else replan
        if not is_int(replan) or not 1 <= replan <= H:
            raise ValueError(f"replan must be an integer in [1, H={H}], got {replan!r}")
        super().__init__(
            chunk_size=replan,
            action_ensemble=action_ensemble,
            max_batch_size=max_batch_size,
            max_wait_time=max_wait_time,
            **kwargs,
        )
        self.policy = policy
        self.replan = replan
        key_map = {
            f"images/{image_key}": CAMERA_KEYS["image"],
            f"images/{wrist_key}": CAMERA_KEYS["wrist_image"],
            "states": STATE_KEY,
            "task_description": INSTRUCTION_KEY,
        }
        self.adapter = PolicyAdapter(
            policy, fs=fs, key_map=key_map, resize=resize, seed=seed, noise_scale=noise_scale
        )
        self.image_key, self.wrist_key = image_key, wrist_key

    # -- inference -------------------------------------------------------------------------
    def predict(self, obs: dict, ctx: SessionContext) -> dict:
        """One observation -> ``{"actions": [H, action_dim]}`` (vla-eval buffers ``replan``)."""
        return self.adapter.infer(flatten_observation(obs))

    def predict_batch(self, obs_batch: list[dict], ctx_batch: list[SessionContext]) -> list[dict]:
        """Concurrent sessions' observations -> one batched policy query per ``fs``."""
        return self.adapter.infer_batch([flatten_observation(o) for o in obs_batch])

    # -- what the benchmark must send, and what we send back ---------------------------------
    def get_observation_params(self) -> dict[str, Any]:
        reads = set(self.policy.encoder.in_keys)
        return {
            "send_wrist_image": CAMERA_KEYS["wrist_image"] in reads,
            "send_state": STATE_KEY in reads,
        }

    def get_observation_spec(self) -> dict[str, DimSpec]:
        reads = set(self.policy.encoder.in_keys)
        spec: dict[str, DimSpec] = {}
        if CAMERA_KEYS["image"] in reads:
            spec[self.image_key] = IMAGE_RGB
        if CAMERA_KEYS["wrist_image"] in reads:
            spec[self.wrist_key] = IMAGE_RGB
        if INSTRUCTION_KEY in reads:
            spec["language"] = LANGUAGE
        if STATE_KEY in reads:
            state_dim = self.policy.config.state_dim
            spec["state"] = STATE_EEF_POS_AA_GRIP if state_dim == 8 else RAW
        return spec

    def get_action_spec(self) -> dict[str, DimSpec]:
        if self.policy.config.action_dim == 7:  # LIBERO: delta xyz, delta axis-angle, gripper
            return {
                "position": POSITION_DELTA,
                "rotation": ROTATION_AA,
                "gripper": GRIPPER_CLOSE_POS,
            }
        return {"actions": RAW}


if __name__ == "__main__":
    from vla_eval.model_servers.serve import run_server

    run_server(FlowVLAModelServer)
