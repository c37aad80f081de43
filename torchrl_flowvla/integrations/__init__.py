"""Bridges to other tools: OpenPI's websocket policy protocol (:mod:`.openpi`) and a
vla-eval model server (:mod:`.vla_eval`)."""
