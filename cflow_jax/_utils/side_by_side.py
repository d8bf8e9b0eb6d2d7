"""Independent calls of one compiled program, run side by side on the CPU's cores.

XLA's CPU backend runs a small program (a flow's EM on a few demonstrations) on about one
core, and jax's asynchronous dispatch still runs one device's programs one after another, so
a Python loop over sweep members or capacity folds leaves the other cores idle.
``map_side_by_side`` makes the first call alone (it compiles the program; first calls made
together would each compile it) and the rest on a pool of one thread per core: jax releases
the GIL while a program runs. Results come back in input order and equal those of the same
calls made one after another (the same program on the same inputs; tested). jax settings
made with context managers (``jax.enable_x64``, ``jax.default_device``, ...) are
thread-local, so every worker call runs under the calling thread's.

Measured on 2 cores (14 C-FlowHMMs of a sweep, K = 3..9 x 2 seeds, one LASA skill): the 13
members after the first 20.7 s one after another, 19.3 s dispatched asynchronously without
waiting, 8.6 s on two threads.
"""

from __future__ import annotations

import contextlib
import os
from concurrent.futures import ThreadPoolExecutor
from typing import Callable, Sequence

import jax
import numpy as np

MAX_WORKERS = 8
"""At most this many threads, whatever the core count (each program also uses XLA's own threads)."""


def worker_count() -> int:
    """Threads for side-by-side calls: the cores this process may use, at most MAX_WORKERS."""
    try:
        cores = len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        cores = os.cpu_count() or 1
    return max(1, min(cores, MAX_WORKERS))


def _thread_local_settings() -> list:
    """(state, value) of every jax setting the calling thread holds in a context manager."""
    try:
        from jax._src.config import config_states
    except ImportError:  # a jax without the registry: carry float64 at least
        x64 = jax.dtypes.canonicalize_dtype(np.float64) == np.float64
        return [(jax.enable_x64, True)] if x64 else []
    settings = []
    for state in config_states.values():
        value, default = state.value, state.get_global()
        try:
            changed = bool(value != default)
        except Exception:  # a value without a plain comparison
            changed = value is not default
        if changed:
            settings.append((state, value))
    return settings


def map_side_by_side(fn: Callable, items: Sequence, on_result: Callable | None = None, first_alone: bool = True,
                     program_of: Callable | None = None) -> list:
    """[fn(item) for item in items], the first call alone and the rest on ``worker_count()`` threads.

    fn must block until its result is on the host (e.g. end in np.asarray / jax.device_get),
    so a thread is busy exactly while its program runs. on_result(result) is called once per
    result, in input order (e.g. to advance a progress bar). Exceptions propagate.
    first_alone=False: every call on the threads (the program is compiled already).
    program_of: item -> a hashable key of the program its call compiles (e.g. its data shape),
    for calls of several programs: the first call of every program run together (each
    compiles its own), then the others (no two threads compile one program); results still
    in input order, on_result in the order the two rounds give them. Implies first_alone=False.
    """
    items = list(items)
    if program_of is not None:
        keys = [program_of(item) for item in items]
        firsts = [i for i, k in enumerate(keys) if keys.index(k) == i]
        rest = [i for i in range(len(items)) if keys.index(keys[i]) != i]
        out = {}
        for round_ in (firsts, rest):
            done = map_side_by_side(fn, [items[i] for i in round_], on_result, first_alone=False)
            out.update(zip(round_, done))
        return [out[i] for i in range(len(items))]
    results = []

    def keep(result):
        if on_result is not None:
            on_result(result)
        results.append(result)

    if not items:
        return results
    rest = items
    if first_alone:
        keep(fn(items[0]))
        rest = items[1:]
    settings = _thread_local_settings()

    def in_callers_settings(item):
        with contextlib.ExitStack() as stack:
            for state, value in settings:
                stack.enter_context(state(value))
            return fn(item)

    workers = min(worker_count(), len(rest))
    if workers <= 1:
        for item in rest:
            keep(fn(item))
        return results
    with ThreadPoolExecutor(max_workers=workers, thread_name_prefix="cflow_jax") as pool:
        for result in pool.map(in_callers_settings, rest):
            keep(result)
    return results
