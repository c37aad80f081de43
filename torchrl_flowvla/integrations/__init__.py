"""Bridges to other tools: OpenPI's websocket policy protocol (:mod:`.openpi`)."""
