"""Workarounds for TorchRL behaviours that would otherwise hang or fail here (0.15)."""

from __future__ import annotations

__all__ = ["shutdown_collector"]


def shutdown_collector(collector) -> None:
    """``collector.shutdown()``, then shuts its weight-sync schemes down explicitly.

    TorchRL 0.15's ``SharedMemWeightSyncScheme`` otherwise shuts itself down in ``__del__``,
    which puts to a multiprocessing queue and so starts its feeder thread from inside garbage
    collection; that deadlocked the process intermittently here (the main thread waiting
    forever in ``Thread.start`` under ``WeightSyncScheme.__del__``)."""
    try:
        collector.shutdown()
    finally:
        schemes = getattr(collector, "_weight_sync_schemes", None) or {}
        for scheme in list(schemes.values()):
            scheme.shutdown()
