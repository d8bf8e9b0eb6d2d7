"""Checkpoints (layer 4): ``cj.save`` / ``cj.load`` (``checkpoint``), the directory format with
atomic orbax writes (``io``), configs and leaves (``codec``), the pytree a config rebuilds
(``templates``). Monitors on disk build on it in ``cflow_jax.monitor.checkpoint``.
"""
