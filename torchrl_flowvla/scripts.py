"""The console commands (``[project.scripts]`` in pyproject.toml), each a thin call into the
module that owns it:

| command | what it runs | options |
|---|---|---|
| ``flowvla-train`` | the tabletop VLA recipe (:func:`~torchrl_flowvla.experiments.tabletop.train_and_evaluate`) | Hydra: ``preset=cpu schedule=uniform ...`` |
| ``flowvla-evaluate`` | closed-loop evaluation of a checkpoint (:mod:`torchrl_flowvla.evaluate`) | ``checkpoint=... suites=[...]`` |
| ``flowvla-serve`` | the OpenPI-protocol policy server (:mod:`torchrl_flowvla.serve`) | ``checkpoint=... port=...`` |
| ``flowvla-reproduce`` | every recipe of the paper, then PAPER.md (:mod:`torchrl_flowvla.reproduce`) | ``preset=cpu root=results`` |
| ``flowvla-demos`` | the expert demo writer (:mod:`torchrl_flowvla.write_demos`) | ``out=DIR n=50`` |
| ``flowvla-diagnose`` | the decoder diagnostic of a checkpoint (:mod:`torchrl_flowvla.diagnose_decoder`) | ``checkpoint=... data=DIR`` |
"""

from __future__ import annotations

__all__ = ["demos", "diagnose", "evaluate", "reproduce", "serve", "train"]


def train() -> None:
    from torchrl_flowvla.experiments.tabletop.main import main

    main()


def evaluate() -> None:
    from torchrl_flowvla.evaluate import main

    main()


def diagnose() -> None:
    from torchrl_flowvla.diagnose_decoder import main

    main()


def serve() -> None:
    from torchrl_flowvla.serve import main

    main()


def reproduce() -> None:
    from torchrl_flowvla.reproduce import main

    main()


def demos() -> None:
    from torchrl_flowvla.write_demos import main

    main()
