"""Checkpoints (layer 4, below ``fitting/`` and ``monitor/``): the directory format with atomic
orbax writes (``io``), configs and leaves (``codec``), the pytree a config rebuilds
(``templates``). Monitors on disk build on it in ``cflow_jax.monitor.checkpoint``; ``cj.save`` /
``cj.load`` (``cflow_jax.save_load``, layer 5) dispatch to both.
"""
