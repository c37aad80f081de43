"""The paper's remaining VLA studies on the tabletop suites (its Section 5 and appendix), one
mode of this recipe each:

- ``conditions``: the H10 shift(4) policy with the image, prompt, wrist camera or state
  removed, trained without it (``drop``) and masked at evaluation (``mask``);
- ``horizon``: long-suite policies at H in {10, 20, 30, 40}, uniform against shift(4);
- ``replan``: the schedule study's policies at r in {1, 2, 5, 10} on the long suite;
- ``padded``: loss on the 4 physical dims ("Mask4") against all 32 padded dims ("Full32");
- ``robustness``: the shift(4) policy on each perturbation probe;
- ``shift_sweep``: the varied evaluation set (seeded mild combinations), fs=1 against fs=10;
- ``profiles``: held-out v-MSE profiles and the one-step readiness of every recipe.

Each trains through ``tabletop_vla`` (cached by config hash) and evaluates through the
Evaluator (cached per cell), then writes ``results.json``, ``summary.md`` (our table beside
the paper's, the claims checked with paired tests) and the paper's figure.

    python recipes/tabletop_studies/run.py study=conditions preset=ci|cpu|paper \\
        data_path=... root=results
    python -m torchrl_flowvla.experiments.tabletop.studies.main study=conditions ...   # the same

Paper coordinate: ``t = 0`` is noise, ``t = 1`` is data.
"""

from __future__ import annotations

import hydra
from hydra.core.hydra_config import HydraConfig
from omegaconf import DictConfig

from torchrl_flowvla._checks import is_int
from torchrl_flowvla.experiments.recipe import start_run
from torchrl_flowvla.experiments.tabletop.studies import MODULES as STUDIES
from torchrl_flowvla.io import atomic_write_text

from .policies import Ledger

MIN_CELL = 20  # episodes per (recipe, fs, suite) cell below which no claim is judged


def validate(cfg: DictConfig) -> None:
    """The study name and every value it reads are checked before any work."""
    if cfg.study not in STUDIES:
        raise ValueError(f"unknown study {cfg.study!r}; the studies are {sorted(STUDIES)}")
    if not is_int(cfg.parallel_runs) or cfg.parallel_runs < 1:
        raise ValueError(f"parallel_runs must be an integer >= 1, got {cfg.parallel_runs!r}")
    STUDIES[cfg.study].validate(cfg)


@hydra.main(
    config_path="pkg://torchrl_flowvla.experiments.conf.tabletop_studies",
    config_name="config",
    version_base="1.3",
)
def main(cfg: DictConfig) -> None:
    run = start_run(cfg, f"tabletop_{cfg.study}", validate)
    ledger = Ledger()
    report = STUDIES[cfg.study].run(cfg, run, ledger)
    report["claims"] = [str(c) for c in report["claims"]]  # each Claim's sentence
    sizes = [r["n"] for r in report["rows"] if r.get("n") is not None and r.get("suite") != "all"]
    if sizes and min(sizes) < MIN_CELL:  # the ci preset: the pipeline, not a result
        report["claims"] = [
            f"not testable at this size ({min(sizes)} episodes in a cell, under {MIN_CELL}): " + c
            for c in report["claims"]
        ]
        report["summary"] = [
            f"- not testable at this size ({min(sizes)} episodes in a cell, under {MIN_CELL}): "
            + line[2:]
            if line.startswith("- ")
            else line
            for line in report["summary"]
        ]
    spent = ledger.summary()
    n = len(spent["policies"])
    run.write_results(
        report["rows"],
        claims=report["claims"],
        pending=report.get("pending", []),
        overrides=list(HydraConfig.get().overrides.task),  # what this result covers
        **spent,
    )
    lines = [
        *report["summary"],
        "",
        f"Compute, cached work included: {spent['training_s']:.0f} s of training "
        f"({n} {'policy' if n == 1 else 'policies'}) and {spent['episodes_s']:.0f} s of episodes "
        "(their wall time over the workers).",
        "",
        f"Wall time of this invocation: {run.elapsed:.0f} s (cached policies and cells cost "
        "nothing).",
        "",
    ]
    atomic_write_text(run.out_dir / "summary.md", "\n".join(lines))
    print("\n".join(lines))


if __name__ == "__main__":
    main()
