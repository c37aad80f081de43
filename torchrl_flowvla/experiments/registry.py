"""The one registry of the paper's experiments: what each runs, what it needs first, the
paper's finding it checks and where its claims come from.

``reproduce`` derives its stages from the dependencies (every experiment runs after the ones
it reads, those of a stage at once), and the PAPER.md writer lists the paper's items in the
paper's order with each experiment's claims. Compare OpenPI's ``_CONFIGS`` / ``get_config``.

    from torchrl_flowvla.experiments.registry import EXPERIMENTS, stages
    [e.name for e in stages()[1]]   # what runs once the first stage is done
"""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Callable
from pathlib import Path

from torchrl_flowvla.experiments.claims import (
    Claim,
    class_to_image_claims,
    mnist_claims,
    toy_claims,
)

__all__ = ["EXPERIMENTS", "Experiment", "PAPER_ITEMS", "STEPS", "STUDIES", "get", "stages"]

#: the tabletop studies (modes of ``recipes/tabletop_studies/run.py``, modules of
#: :mod:`torchrl_flowvla.experiments.tabletop.studies`)
STUDIES = ("conditions", "horizon", "replan", "padded", "robustness", "shift_sweep", "profiles")


@dataclasses.dataclass(frozen=True)
class Experiment:
    """One experiment of the paper.

    Attributes:
        name: its step name; it writes ``<root>/<name>/<preset>``.
        depends: the experiments whose results (policies, cells) it reads.
        section: the paper's table or figure it rebuilds; None for a step no section shows.
        finding: what the paper found there.
        kind: how it runs: ``train`` (its own experiment module, ``recipes/<name>/train.py``),
            ``schedules`` (``recipes/tabletop_schedules/run.py``), ``study`` (a mode of
            ``recipes/tabletop_studies/run.py``), ``report`` (a table of committed cells that
            a script writes, which PAPER.md shows and ``reproduce`` does not run), or
            ``none`` (not runnable here).
        claims: reads the step's folder and returns its claims; None: the claims the
            experiment wrote itself (``results.json["claims"]``, else its summary's claims).
        paper_rank: its place in the paper's order (PAPER.md's sections).
        preset: the preset PAPER.md reads its results at, whatever PAPER.md's own (a
            ``report`` measured at one preset only); None: PAPER.md's.
        also_at: more presets PAPER.md shows the section at, after its own, where they have
            results (the 40-task ``cpu40`` beside the 8-task ``cpu``).
    """

    name: str
    depends: tuple[str, ...] = ()
    section: str | None = None
    finding: str = ""
    kind: str = "train"
    claims: Callable[[Path], list[Claim]] | None = None
    paper_rank: int | None = None
    preset: str | None = None
    also_at: tuple[str, ...] = ()

    def read_claims(self, folder: Path) -> list[Claim] | None:
        """Its claims on the results in ``folder``: its checker's, or the sentences it wrote
        to ``results.json["claims"]`` read back as :class:`Claim`; None when neither is
        there (results written before experiments recorded their claims)."""
        if self.claims is not None:
            return self.claims(folder)
        results = folder / "results.json"
        data = json.loads(results.read_text()) if results.exists() else None
        if isinstance(data, dict) and isinstance(data.get("claims"), list):
            return [Claim.parse(c) for c in data["claims"]]
        return None

    @property
    def runnable(self) -> bool:
        """Whether ``reproduce`` runs it (a step)."""
        return self.kind not in ("none", "report")

    @property
    def reported(self) -> bool:
        """Whether PAPER.md reads results for it (a step, or a report)."""
        return self.kind != "none"

    @property
    def module(self) -> str | None:
        """Its module under :mod:`torchrl_flowvla.experiments`, whose ``main`` (Hydra) runs
        it: ``python -m torchrl_flowvla.experiments.<module>``."""
        if not self.runnable:
            return None
        if self.kind == "train" and self.name == "tabletop_vla":
            return "tabletop.main"
        if self.kind == "schedules":
            return "tabletop.schedules"
        return "tabletop.studies.main" if self.kind == "study" else self.name

    @property
    def study(self) -> str | None:
        return self.name.removeprefix("tabletop_") if self.kind == "study" else None


_TABLE = "tabletop_schedules"
#: every experiment, in the order ``reproduce`` lists and runs them within a stage
EXPERIMENTS: tuple[Experiment, ...] = (
    Experiment(
        "toy_ring",
        section="Section 3, Fig. 1: the 8-mode ring toy",
        finding="condition strength shapes R_v(t,c): R_v(0) falls from the unconditioned ring "
        "to exact mode identity, and the learned v-MSE follows the oracle",
        claims=toy_claims,
        paper_rank=0,
    ),
    Experiment(
        "mnist_image_to_text",
        section="Section 4, Figs. 4-6: image-to-text MNIST and its ablations",
        finding="high-noise training (Beta(0.5,1)) and pure noise decode well in one step; a "
        "weaker encoder degrades one-step, and a larger decoder does not compensate",
        claims=mnist_claims,
        paper_rank=1,
    ),
    Experiment(
        "class_to_image",
        section="Section 4, the class-to-image contrast",
        finding="a sparse condition: a U-shaped v-MSE profile with its minimum mid-path, and "
        "one step worse than ten",
        claims=class_to_image_claims,
        paper_rank=2,
    ),
    Experiment("tabletop_vla"),
    Experiment(
        _TABLE,
        section="Section 5, Table: H10 time-schedule controls",
        finding="high-noise schedules improve one-step; under shift(4) one step matches or "
        "beats ten; shift(8) hurts ten-step most; pure noise is competitive at one step",
        kind="schedules",
        paper_rank=3,
        also_at=("cpu40",),
    ),
    Experiment(
        "tabletop_decoder",
        section="Beyond the paper: when one step beats ten here, and the decoding noise",
        finding="a uniform-trained policy decodes better in ten Euler steps than in one "
        "(91.7% against 85.5% over the LIBERO suites), at the decoding noise x0 ~ N(0, I); "
        "the paper does not vary the noise",
        kind="report",
        paper_rank=4,
        preset="cpu40",
    ),
    Experiment(
        "tabletop_conditions",
        depends=(_TABLE,),
        section="Section 5, Table: condition ablations",
        finding="no state is catastrophic, no image keeps non-trivial success, no prompt hurts "
        "Goal most",
        kind="study",
        paper_rank=7,
    ),
    Experiment(
        "tabletop_horizon",
        depends=(_TABLE,),
        section="Section 5, Fig.: action-horizon controls",
        finding="the one-step advantage shrinks as H grows; high noise still beats uniform at "
        "each H",
        kind="study",
        paper_rank=6,
    ),
    Experiment(
        "tabletop_replan",
        depends=(_TABLE,),
        section="Appendix, Table: H10 replanning sensitivity",
        finding="a checkpoint looks much worse under r=1 or 2 than r=5 or 10",
        kind="study",
        paper_rank=13,
    ),
    Experiment(
        "tabletop_robustness",
        depends=(_TABLE,),
        section="Section 6, Fig.: LIBERO-Pro robustness probe",
        finding="one step is not more brittle: 15 of 16 cells within 5 points of ten steps",
        kind="study",
        paper_rank=10,
        also_at=("cpu40",),
    ),
    Experiment(
        "tabletop_padded",
        depends=("tabletop_horizon",),
        section="Appendix, Table: padded-action supervision",
        finding="masking the loss to the physical dims beats supervising all 32 at one step",
        kind="study",
        paper_rank=12,
    ),
    Experiment(
        "tabletop_shift_sweep",
        depends=(_TABLE, "tabletop_horizon"),
        section="Section 6, Fig. and appendix tables: LIBERO-Plus distribution shift",
        finding="all 18 comparable recipes on or above the one-step = ten-step diagonal, mean "
        "margin +5.4",
        kind="study",
        paper_rank=9,
    ),
    Experiment(
        "tabletop_profiles",
        depends=(
            "toy_ring",
            "mnist_image_to_text",
            "class_to_image",
            _TABLE,
            "tabletop_conditions",
            "tabletop_horizon",
            "tabletop_padded",
        ),
        section="Section 5, Fig.: velocity-field diagnostics (and our one-step readiness)",
        finding="VLA v-MSE profiles are lowest at the noise end and rise toward data; "
        "class-to-image is U-shaped",
        kind="study",
        paper_rank=5,
    ),
    Experiment(
        "full_encoder",
        section="Section 5, Table: the full-encoder model (H10 alpha=3)",
        finding="not testable here: the full-encoder model (a SigLIP + Gemma stack, 256 x 150k "
        "steps) needs a GPU; tabletop_vla's paper preset is our closest, on a GPU "
        "(device=cuda)",
        kind="none",
        paper_rank=8,
    ),
    Experiment(
        "real_robot",
        section="Section 6, Table: real-robot bimanual tasks",
        finding="not testable here: it needs the Yam robot and pi0.5 fine-tunes; no simulator "
        "stands in",
        kind="none",
        paper_rank=11,
    ),
)
_BY_NAME = {e.name: e for e in EXPERIMENTS}


def get(name: str) -> Experiment:
    """The experiment named ``name`` (a clear error naming the known ones)."""
    if name not in _BY_NAME:
        raise ValueError(f"unknown experiment {name!r}; the experiments are {sorted(_BY_NAME)}")
    return _BY_NAME[name]


def stages() -> list[list[Experiment]]:
    """The runnable experiments in dependency stages: each after every one it depends on,
    those of one stage independent of each other (listed in registry order)."""
    level: dict[str, int] = {}

    def depth(e: Experiment, seen: tuple[str, ...] = ()) -> int:
        if e.name in seen:
            raise ValueError(f"the experiments depend on each other in a circle: {seen}")
        if e.name not in level:
            level[e.name] = 1 + max((depth(get(d), (*seen, e.name)) for d in e.depends), default=-1)
        return level[e.name]

    runnable = [e for e in EXPERIMENTS if e.runnable]
    out: list[list[Experiment]] = [[] for _ in range(1 + max(depth(e) for e in runnable))]
    for e in runnable:
        out[depth(e)].append(e)
    return out


#: every runnable experiment's name, stage by stage
STEPS = tuple(e.name for stage in stages() for e in stage)
#: the paper's items in its order (PAPER.md's sections)
PAPER_ITEMS = tuple(sorted((e for e in EXPERIMENTS if e.section), key=lambda e: e.paper_rank or 0))
