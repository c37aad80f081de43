"""Closed-loop evaluation: the :class:`Evaluator` and its config, cells on disk, actors,
latency, the paired statistics, tables, figures and the lever / seed / curve reports.

The names below are loaded on first use (PEP 562): importing this package imports no
environment.
"""

from __future__ import annotations

from torchrl_flowvla._lazy import lazy_exports

#: public name -> the module that defines it
_EXPORTS = {
    "EvalConfig": "config",
    "EvaluationError": "config",
    "Evaluator": "closed_loop",
    "make_eval_actor": "actors",
    "make_eval_env": "actors",
    "probe_observation": "latency",
    "query_latency": "latency",
    "torch_threads": "latency",
    "wilson_interval": "statistics",
    "mcnemar_exact": "statistics",
    "paired_bootstrap": "statistics",
    "success_rates": "tables",
    "paired_comparison": "tables",
    "schedule_table": "tables",
    "lever_table": "levers",
    "seed_table": "seeds",
    "curve_points": "curve",
}
__all__, __getattr__, __dir__ = lazy_exports(__name__, _EXPORTS)
