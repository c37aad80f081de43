"""Training-time schedules for the flow time ``t``.

Coordinate: the paper's, ``t = 0`` is noise and ``t = 1`` is data. OpenPI uses
``t_op = 1 - t``; see :func:`to_openpi_time`, :func:`from_openpi_time` and the
:class:`OpenPITime` wrapper.

Every sampler is a TensorDict module with no input keys that writes ``flow_time``
(shape ``[*B]``, the tensordict's batch shape), draws from an explicit
``torch.Generator`` and exposes :meth:`TimeSampler.density` (and :meth:`TimeSampler.cdf`)
where a closed form exists. :func:`make_time_sampler` builds any of them from a
config: a string such as ``"shift(4, beta(1, 1.5))"`` or a mapping
``{"name": "shift", "alpha": 4, "base": {"name": "beta", "a": 1, "b": 1.5}}``.
"""

from __future__ import annotations

import ast
import copy
import math
from collections.abc import Mapping, Sequence
from typing import Any

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey

from torchrl_flowvla._checks import is_int
from torchrl_flowvla.components.keys import FLOW_TIME

__all__ = [
    "TimeSampler",
    "UniformTime",
    "BetaTime",
    "ShiftedTime",
    "LogitNormalTime",
    "PureNoiseTime",
    "OpenPITime",
    "TIME_SAMPLERS",
    "make_time_sampler",
    "schedule_spec",
    "to_openpi_time",
    "from_openpi_time",
    "check_sample_shape",
]


def to_openpi_time(t: torch.Tensor) -> torch.Tensor:
    """Paper coordinate (``t=0`` noise) -> OpenPI coordinate (``t_op=1`` noise)."""
    return 1.0 - t


def from_openpi_time(t_op: torch.Tensor) -> torch.Tensor:
    """OpenPI coordinate (``t_op=1`` noise) -> paper coordinate (``t=0`` noise)."""
    return 1.0 - t_op


def _refuse_bool(name: str, value: Any, sampler: str) -> None:
    if isinstance(value, bool):
        raise TypeError(f"{sampler}: {name} must be a number, not a boolean, got {name}={value!r}")


def _positive(name: str, value: Any, sampler: str) -> float:
    _refuse_bool(name, value, sampler)
    try:
        value = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{sampler}: {name} must be a number, got {value!r}") from None
    if not math.isfinite(value) or value <= 0:
        raise ValueError(f"{sampler}: {name} must be a finite number > 0, got {name}={value!r}")
    return value


def _finite(name: str, value: Any, sampler: str) -> float:
    _refuse_bool(name, value, sampler)
    try:
        value = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{sampler}: {name} must be a number, got {value!r}") from None
    if not math.isfinite(value):
        raise ValueError(f"{sampler}: {name} must be finite, got {name}={value!r}")
    return value


def check_sample_shape(shape) -> tuple[int, ...]:
    """Validates the shape asked of :meth:`TimeSampler.sample`: integers ``>= 0``."""
    if is_int(shape):
        shape = (shape,)
    try:
        dims = tuple(shape)
    except TypeError:
        raise TypeError(f"shape must be a sequence of ints, got {shape!r}") from None
    if any(isinstance(d, bool) or not isinstance(d, int | torch.SymInt) or d < 0 for d in dims):
        raise ValueError(f"shape must hold integers >= 0, got shape={dims!r}")
    return dims


def _base_sampler(base: Any, sampler: str) -> TimeSampler:
    if not isinstance(base, TimeSampler | str | Mapping):
        raise TypeError(
            f"{sampler}: base must be a time schedule (a name such as 'uniform', a spec such as "
            f"'beta(1, 1.5)' or a mapping), got base={base!r}"
        )
    return make_time_sampler(base)


def _fmt(x: float) -> str:
    return repr(float(x))


class TimeSampler(TensorDictModuleBase):
    """Base class: draws ``t ~ p(t)`` on ``[0, 1]`` (paper coordinate, ``t=0`` is noise).

    Keyword Args:
        out_key: where :meth:`forward` writes the time, shape ``[*B]``. Default ``"flow_time"``.
    """

    name: str = "base"
    has_density: bool = True

    def __init__(self, *, out_key: NestedKey = FLOW_TIME) -> None:
        super().__init__()
        self.in_keys = []
        self.out_keys = [out_key]

    # -- to implement -------------------------------------------------------------------------
    def sample(
        self,
        shape: Sequence[int] | torch.Size,
        *,
        generator: torch.Generator | None = None,
        device: torch.device | str | None = None,
        dtype: torch.dtype = torch.float32,
    ) -> torch.Tensor:
        """Returns ``t`` of shape ``shape`` in ``[0, 1]``."""
        raise NotImplementedError

    def density(self, t: torch.Tensor) -> torch.Tensor:
        """Closed-form density ``p(t)`` on ``[0, 1]``; raises where none exists."""
        raise NotImplementedError(f"{self.spec} has no closed-form density")

    def cdf(self, t: torch.Tensor) -> torch.Tensor:
        """Closed-form CDF ``P(T <= t)``; raises where torch has none (e.g. Beta)."""
        raise NotImplementedError(f"{self.spec} has no closed-form CDF in torch")

    @property
    def spec(self) -> str:
        """Canonical string form; ``make_time_sampler(s.spec)`` rebuilds the sampler."""
        raise NotImplementedError

    def to_config(self) -> dict:
        """Mapping form; ``make_time_sampler(s.to_config())`` rebuilds the sampler."""
        raise NotImplementedError

    # -- shared -------------------------------------------------------------------------------
    def forward(
        self, tensordict: TensorDictBase, *, generator: torch.Generator | None = None
    ) -> TensorDictBase:
        """Writes ``t`` of shape ``tensordict.batch_size`` at ``out_keys[0]``."""
        t = self.sample(tensordict.batch_size, generator=generator, device=tensordict.device)
        tensordict.set(self.out_keys[0], t)
        return tensordict

    def __repr__(self) -> str:
        return f"{type(self).__name__}({self.spec!r}, out_key={self.out_keys[0]!r})"


class UniformTime(TimeSampler):
    """``t ~ U(0, 1)``."""

    name = "uniform"

    def sample(self, shape, *, generator=None, device=None, dtype=torch.float32):
        return torch.rand(
            check_sample_shape(shape), generator=generator, device=device, dtype=dtype
        )

    def density(self, t):
        return ((t >= 0) & (t <= 1)).to(t.dtype)

    def cdf(self, t):
        return t.clamp(0.0, 1.0)

    @property
    def spec(self):
        return "uniform"

    def to_config(self):
        return {"name": "uniform"}


class BetaTime(TimeSampler):
    """``t ~ Beta(a, b)``. ``Beta(0.5, 1)`` is the paper's MNIST high-noise schedule;
    OpenPI's ``Beta(1.5, 1)`` in its own coordinate is ``Beta(1, 1.5)`` here."""

    name = "beta"

    def __init__(self, a: float, b: float, *, out_key: NestedKey = FLOW_TIME) -> None:
        super().__init__(out_key=out_key)
        self.a = _positive("a", a, "beta")
        self.b = _positive("b", b, "beta")

    def sample(self, shape, *, generator=None, device=None, dtype=torch.float32):
        conc = torch.tensor([self.a, self.b], dtype=torch.float64, device=device)
        conc = conc.expand(*check_sample_shape(shape), 2).contiguous()
        # Beta(a, b) is the first coordinate of Dirichlet(a, b): torch's own Beta does this.
        return torch._sample_dirichlet(conc, generator=generator)[..., 0].to(dtype)

    def density(self, t):
        a, b = self.a, self.b
        log_norm = math.lgamma(a) + math.lgamma(b) - math.lgamma(a + b)
        inside = (t > 0) & (t < 1)
        tc = t.clamp(1e-12, 1 - 1e-12)
        logp = (a - 1) * torch.log(tc) + (b - 1) * torch.log1p(-tc) - log_norm
        return torch.where(inside, logp.exp(), torch.zeros_like(t))

    @property
    def spec(self):
        return f"beta({_fmt(self.a)}, {_fmt(self.b)})"

    def to_config(self):
        return {"name": "beta", "a": self.a, "b": self.b}


class ShiftedTime(TimeSampler):
    """High-noise shift of a base schedule: ``t = u / (1 + (alpha - 1)(1 - u))``, ``u ~ base``.

    ``alpha = 1`` is the base itself; a larger ``alpha`` moves mass toward ``t = 0`` (noise).
    In OpenPI's coordinate this is SD3's ``t_op' = alpha t_op / (1 + (alpha - 1) t_op)``.
    """

    name = "shift"

    def __init__(
        self,
        alpha: float,
        base: TimeSampler | str | Mapping | None = None,
        *,
        out_key: NestedKey = FLOW_TIME,
    ) -> None:
        super().__init__(out_key=out_key)
        self.alpha = _positive("alpha", alpha, "shift")
        self.base = _base_sampler(UniformTime() if base is None else base, "shift")
        self.has_density = self.base.has_density

    def _forward_map(self, u: torch.Tensor) -> torch.Tensor:
        return u / (1.0 + (self.alpha - 1.0) * (1.0 - u))

    def _inverse_map(self, t: torch.Tensor) -> torch.Tensor:
        return self.alpha * t / (1.0 + (self.alpha - 1.0) * t)

    def sample(self, shape, *, generator=None, device=None, dtype=torch.float32):
        u = self.base.sample(
            check_sample_shape(shape), generator=generator, device=device, dtype=dtype
        )
        return self._forward_map(u)

    def density(self, t):
        jac = self.alpha / (1.0 + (self.alpha - 1.0) * t) ** 2
        return self.base.density(self._inverse_map(t)) * jac

    def cdf(self, t):
        return self.base.cdf(self._inverse_map(t.clamp(0.0, 1.0)))

    @property
    def spec(self):
        return f"shift({_fmt(self.alpha)}, {self.base.spec})"

    def to_config(self):
        return {"name": "shift", "alpha": self.alpha, "base": self.base.to_config()}


class LogitNormalTime(TimeSampler):
    """``t = sigmoid(z)``, ``z ~ N(m, s^2)`` (SD3's logit-normal)."""

    name = "logit_normal"

    def __init__(self, m: float = 0.0, s: float = 1.0, *, out_key: NestedKey = FLOW_TIME):
        super().__init__(out_key=out_key)
        self.m = _finite("m", m, "logit_normal")
        self.s = _positive("s", s, "logit_normal")

    def sample(self, shape, *, generator=None, device=None, dtype=torch.float32):
        z = torch.randn(check_sample_shape(shape), generator=generator, device=device, dtype=dtype)
        return torch.sigmoid(self.m + self.s * z)

    def density(self, t):
        inside = (t > 0) & (t < 1)
        tc = t.clamp(1e-12, 1 - 1e-12)
        z = (torch.logit(tc) - self.m) / self.s
        p = torch.exp(-0.5 * z**2) / (self.s * math.sqrt(2 * math.pi) * tc * (1 - tc))
        return torch.where(inside, p, torch.zeros_like(t))

    def cdf(self, t):
        tc = t.clamp(1e-12, 1 - 1e-12)
        z = (torch.logit(tc) - self.m) / self.s
        out = 0.5 * (1 + torch.erf(z / math.sqrt(2)))
        return torch.where(
            t <= 0, torch.zeros_like(t), torch.where(t >= 1, torch.ones_like(t), out)
        )

    @property
    def spec(self):
        return f"logit_normal({_fmt(self.m)}, {_fmt(self.s)})"

    def to_config(self):
        return {"name": "logit_normal", "m": self.m, "s": self.s}


class PureNoiseTime(TimeSampler):
    """``t = 0`` always: training without interpolation (``x_t = x0``). A point mass, no density."""

    name = "pure_noise"
    has_density = False

    def sample(self, shape, *, generator=None, device=None, dtype=torch.float32):
        return torch.zeros(check_sample_shape(shape), device=device, dtype=dtype)

    def cdf(self, t):
        return (t >= 0).to(t.dtype)

    @property
    def spec(self):
        return "pure_noise"

    def to_config(self):
        return {"name": "pure_noise"}


class OpenPITime(TimeSampler):
    """A schedule given in OpenPI's coordinate, with OpenPI's affine squeeze.

    Draws ``u ~ base`` and sets ``t_op = offset + scale * u`` (OpenPI's coordinate, ``t_op = 1``
    noise), then returns ``t = 1 - t_op`` (paper coordinate). The defaults are exactly OpenPI's
    pi0/pi05 draw, ``Beta(1.5, 1) * 0.999 + 0.001``: ``openpi()`` (or ``openpi(beta(1.5, 1))``)
    is OpenPI's default, and ``t`` stays in ``[0, 0.999]``. ``openpi(beta(1.5, 1), 1, 0)`` is
    the unsqueezed ``beta(1, 1.5)`` of the paper coordinate.
    """

    name = "openpi"

    def __init__(
        self,
        base: TimeSampler | str | Mapping | None = None,
        scale: float = 0.999,
        offset: float = 0.001,
        *,
        out_key: NestedKey = FLOW_TIME,
    ):
        super().__init__(out_key=out_key)
        self.base = _base_sampler("beta(1.5, 1)" if base is None else base, "openpi")
        self.scale = _positive("scale", scale, "openpi")
        self.offset = _finite("offset", offset, "openpi")
        if self.offset < 0 or self.offset + self.scale > 1 + 1e-12:
            raise ValueError(
                "openpi: need offset >= 0 and offset + scale <= 1 so that t_op stays in [0, 1], "
                f"got scale={self.scale!r}, offset={self.offset!r}"
            )
        self.has_density = self.base.has_density

    def sample(self, shape, *, generator=None, device=None, dtype=torch.float32):
        u = self.base.sample(
            check_sample_shape(shape), generator=generator, device=device, dtype=dtype
        )
        return from_openpi_time(self.offset + self.scale * u)

    def density(self, t):
        return self.base.density((to_openpi_time(t) - self.offset) / self.scale) / self.scale

    def cdf(self, t):
        # P(T <= t) = P(t_op >= 1 - t) = 1 - F_base((1 - t - offset) / scale)
        return 1.0 - self.base.cdf(((to_openpi_time(t) - self.offset) / self.scale).clamp(0, 1))

    @property
    def spec(self):
        return f"openpi({self.base.spec}, {_fmt(self.scale)}, {_fmt(self.offset)})"

    def to_config(self):
        return {
            "name": "openpi",
            "base": self.base.to_config(),
            "scale": self.scale,
            "offset": self.offset,
        }


#: name -> (class, ordered parameter names)
TIME_SAMPLERS: dict[str, tuple[type[TimeSampler], tuple[str, ...]]] = {
    "uniform": (UniformTime, ()),
    "beta": (BetaTime, ("a", "b")),
    "shift": (ShiftedTime, ("alpha", "base")),
    "logit_normal": (LogitNormalTime, ("m", "s")),
    "pure_noise": (PureNoiseTime, ()),
    "openpi": (OpenPITime, ("base", "scale", "offset")),
}


def _parse_spec(text: str) -> dict:
    """``"shift(4, beta(1, 1.5))"`` -> nested mapping. Parsed with ``ast``, never evaluated."""
    try:
        node = ast.parse(text.strip(), mode="eval").body
    except SyntaxError:
        raise ValueError(
            f"cannot parse time schedule {text!r}; expected e.g. 'beta(0.5, 1.0)'"
        ) from None

    def convert(n: ast.AST) -> Any:
        if isinstance(n, ast.Name):
            return {"name": n.id}
        if isinstance(n, ast.Call) and isinstance(n.func, ast.Name):
            name = n.func.id
            if name not in TIME_SAMPLERS:
                return {"name": name}  # reported by make_time_sampler
            params = TIME_SAMPLERS[name][1]
            if len(n.args) > len(params):
                raise ValueError(
                    f"time schedule {name!r} takes at most {len(params)} arguments "
                    f"{params}, got {len(n.args)} in {text!r}"
                )
            cfg: dict[str, Any] = {"name": name}
            for pname, arg in zip(params, n.args, strict=False):
                cfg[pname] = convert(arg)
            for kw in n.keywords:
                if kw.arg is None:
                    raise ValueError(f"'**' is not allowed in time schedule {text!r}")
                if kw.arg in cfg:
                    raise ValueError(
                        f"time schedule {name!r} got argument {kw.arg!r} both by position and by "
                        f"name in {text!r}"
                    )
                cfg[kw.arg] = convert(kw.value)
            return cfg
        if isinstance(n, ast.Constant) and isinstance(n.value, int | float):
            # a boolean passes through: the sampler's own check names the argument
            return n.value
        if isinstance(n, ast.UnaryOp) and isinstance(n.op, ast.USub | ast.UAdd):
            v = convert(n.operand)
            if isinstance(v, int | float):
                return -v if isinstance(n.op, ast.USub) else v
        raise ValueError(f"unsupported expression {ast.unparse(n)!r} in time schedule {text!r}")

    out = convert(node)
    if not isinstance(out, dict):
        raise ValueError(f"time schedule {text!r} must name a schedule, e.g. 'uniform'")
    return out


#: a schedule's text -> (its parsed mapping, its canonical spec): each text is parsed once per
#: process; the canonical spec maps to the same entry, so passing a spec on re-parses nothing
_PARSED: dict[str, tuple[dict, str]] = {}
_PARSED_MAX = 4096  # distinct texts kept (a sweep over more starts the table afresh)


def _parsed(text: str) -> tuple[dict, str]:
    """``(mapping, canonical spec)`` of a schedule's text, parsed (and checked, by building
    the sampler once) on its first sight only."""
    hit = _PARSED.get(text)
    if hit is None:
        tree = _parse_spec(text)
        spec = _build(copy.deepcopy(tree), FLOW_TIME).spec
        if len(_PARSED) >= _PARSED_MAX:
            _PARSED.clear()
        hit = _PARSED[text] = _PARSED.setdefault(spec, (tree, spec))
    return copy.deepcopy(hit[0]), hit[1]


def schedule_spec(config: TimeSampler | str | Mapping) -> str:
    """The canonical spec of a schedule config (``" shift( 4 )"`` -> ``"shift(4)"``), the
    one form every config, run key and result row holds. Raises ``ValueError`` naming a bad
    schedule. A string is parsed once per process (see :func:`make_time_sampler`)."""
    if isinstance(config, str):
        return _parsed(config)[1]
    return make_time_sampler(config).spec


def make_time_sampler(
    config: TimeSampler | str | Mapping, *, out_key: NestedKey = FLOW_TIME
) -> TimeSampler:
    """Builds a sampler from a name plus parameters.

    ``config`` is a :class:`TimeSampler` (returned as is), a string
    (``"uniform"``, ``"beta(0.5, 1.0)"``, ``"shift(3)"``, ``"shift(4, beta(1, 1.5))"``,
    ``"logit_normal(0, 1)"``, ``"pure_noise"``, ``"openpi(beta(1.5, 1))"``) or a mapping with
    ``name`` and the parameters (a ``base`` may itself be a string or mapping). A string is
    parsed on its first sight in the process only: the config boundary's
    :func:`schedule_spec` and every later build of the same schedule share that parse.
    """
    if isinstance(config, TimeSampler):
        return config
    if isinstance(config, str):
        config = _parsed(config)[0]
    return _build(config, out_key)


def _build(config: Any, out_key: NestedKey) -> TimeSampler:
    if not isinstance(config, Mapping):
        raise TypeError(
            f"time schedule config must be a str or mapping, got {type(config).__name__}"
        )
    config = dict(config)
    name = config.pop("name", None)
    if name not in TIME_SAMPLERS:
        raise ValueError(f"unknown time schedule {name!r}; known: {sorted(TIME_SAMPLERS)}")
    cls, params = TIME_SAMPLERS[name]
    unknown = set(config) - set(params)
    if unknown:
        raise ValueError(
            f"time schedule {name!r} got unknown parameters {sorted(unknown)}; accepted: {list(params)}"
        )
    return cls(**config, out_key=out_key)
