"""Bridges to other tools: OpenPI's websocket policy protocol (:mod:`.openpi`) and a
vla-eval model server (:mod:`.vla_eval`, which needs the optional ``vla-eval`` package).

The names below are loaded on first use (PEP 562): importing this package imports neither
bridge's dependencies.
"""

from __future__ import annotations

from torchrl_flowvla._lazy import lazy_exports

#: public name -> the module that defines it
_EXPORTS = {
    "OPENPI_LIBERO_KEYS": "openpi",
    "PolicyAdapter": "openpi",
    "PolicyServer": "openpi",
    "RequestError": "openpi",
    "serve_in_thread": "openpi",
    "FlowVLAModelServer": "vla_eval",
    "flatten_observation": "vla_eval",
}
__all__, __getattr__, __dir__ = lazy_exports(__name__, _EXPORTS)
