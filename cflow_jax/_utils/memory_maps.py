"""Keeps a long-running process clear of the kernel's limit on memory maps.

XLA's CPU backend maps every compiled kernel into a few memory regions of its own, and jax
keeps every compiled program for the life of the process. A process that compiles many
distinct programs (a test suite, an experiment over many model sizes and folds, a long
notebook session) grows by about three maps per kernel; at Linux's default
``vm.max_map_count`` (65530) the compiler's next ``mmap`` fails and the process dies with a
segmentation fault inside XLA, with no Python error. Measured on this project's test suite
(2 workers): 28 000 maps per worker a quarter of the way through, a crash at about 92 %.

``release_if_crowded`` drops jax's in-memory caches of traced and compiled programs
(``jax.clear_caches()``, which unmaps their code) when the process holds more than
``fraction`` of its limit. Later calls trace and compile again (or load from the persistent
compilation cache); results do not change. ``cj.fit`` and ``cj.sweep`` call it on entry.
Where ``/proc`` is missing (not Linux) it does nothing.
"""

from __future__ import annotations

import sys

_LIMIT_FILE = "/proc/sys/vm/max_map_count"
_MAPS_FILE = "/proc/self/maps"
DEFAULT_FRACTION = 0.5


def map_usage() -> tuple[int, int] | None:
    """(maps this process holds, the kernel's limit), or None where /proc cannot tell."""
    try:
        with open(_LIMIT_FILE, "rb") as f:
            limit = int(f.read().strip())
        with open(_MAPS_FILE, "rb") as f:
            count = f.read().count(b"\n")
    except (OSError, ValueError):
        return None
    return count, limit


def release_if_crowded(fraction: float | None = None) -> bool:
    """Clears jax's caches if this process holds more than ``fraction`` (default
    ``DEFAULT_FRACTION``) of its map limit.

    Returns True when it cleared them. Does nothing before jax is imported.
    """
    fraction = DEFAULT_FRACTION if fraction is None else fraction
    jax = sys.modules.get("jax")
    usage = map_usage()
    if jax is None or usage is None:
        return False
    count, limit = usage
    if count <= fraction * limit:
        return False
    jax.clear_caches()
    return True
