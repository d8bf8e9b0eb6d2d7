"""Calls of one compiled program side by side on the CPU's cores (cflow_jax._utils.side_by_side)."""

from __future__ import annotations

import threading
import time

import jax
import numpy as np
import pytest
from test_sweep import ramp_sequences, small_config

import cflow_jax as cj
from cflow_jax._utils import side_by_side as _side_by_side


def test_results_in_input_order_first_call_alone_and_errors_propagate(monkeypatch):
    monkeypatch.setattr(_side_by_side, "worker_count", lambda: 3)
    running, seen, order = [0], [], []
    lock = threading.Lock()

    def fn(i):
        with lock:
            running[0] += 1
            seen.append((i, running[0], threading.current_thread().name))
        time.sleep(0.02 * (5 - i % 5))  # later items finish first
        with lock:
            running[0] -= 1
        return i * i

    out = _side_by_side.map_side_by_side(fn, range(10), on_result=order.append)
    assert out == order == [i * i for i in range(10)]
    assert seen[0][:2] == (0, 1)  # the first call ran alone
    assert max(r for _, r, _ in seen) > 1  # the rest overlapped
    assert len({name for i, _, name in seen if i > 0}) > 1
    assert _side_by_side.map_side_by_side(fn, []) == []

    def bad(i):
        if i == 4:
            raise ValueError("member 4 failed")
        return i

    with pytest.raises(ValueError, match="member 4 failed"):
        _side_by_side.map_side_by_side(bad, range(8))

    # first_alone=False (the program is compiled already): the first call overlaps the others too.
    seen.clear()
    assert _side_by_side.map_side_by_side(fn, range(2), first_alone=False) == [0, 1]
    assert max(r for _, r, _ in seen) == 2 and all(name.startswith("cflow_jax") for _, _, name in seen)


def test_workers_run_under_the_callers_jax_settings(monkeypatch):
    monkeypatch.setattr(_side_by_side, "worker_count", lambda: 2)

    def dtype(_):
        return str(jax.numpy.zeros(()).dtype)

    with jax.enable_x64(True):
        assert set(_side_by_side.map_side_by_side(dtype, range(5))) == {"float64"}
    with jax.enable_x64(False):
        assert set(_side_by_side.map_side_by_side(dtype, range(5))) == {"float32"}


def test_worker_count_is_the_usable_cores_capped():
    n = _side_by_side.worker_count()
    assert 1 <= n <= _side_by_side.MAX_WORKERS


def test_a_flow_sweep_on_threads_equals_it_one_call_after_another(monkeypatch, rng):
    seqs = ramp_sequences(rng, count=6)
    cfg = small_config(cj.CFlowHMMConfig).replace(max_iters=6, capacity="fixed")
    kw = dict(num_states=[2, 3], seeds=[0, 1], strategy="loop")
    monkeypatch.setattr(_side_by_side, "worker_count", lambda: 2)
    threaded = cj.sweep(cfg, seqs, **kw)
    monkeypatch.setattr(_side_by_side, "worker_count", lambda: 1)
    sequential = cj.sweep(cfg, seqs, **kw)
    for a, b in zip(jax.tree_util.tree_leaves(threaded.models), jax.tree_util.tree_leaves(sequential.models)):
        if jax.dtypes.issubdtype(a.dtype, jax.dtypes.prng_key):
            a, b = jax.random.key_data(a), jax.random.key_data(b)
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    np.testing.assert_array_equal(np.asarray(threaded.train_log_likelihood), np.asarray(sequential.train_log_likelihood))


def test_calls_of_several_programs_compile_each_once_first_then_run_the_rest(monkeypatch):
    """program_of: the first call of every program runs in the first round (together), the others
    after it, so no call overlaps its program's first (compiling) call; results in input order."""
    monkeypatch.setattr(_side_by_side, "worker_count", lambda: 3)
    spans, lock = [], threading.Lock()

    def fn(item):
        program, value = item
        start = time.perf_counter()
        time.sleep(0.02)
        with lock:
            spans.append((program, start, time.perf_counter()))
        return value

    items = [("a", 0), ("a", 1), ("b", 2), ("a", 3), ("c", 4), ("b", 5)]
    assert _side_by_side.map_side_by_side(fn, items, program_of=lambda item: item[0]) == [0, 1, 2, 3, 4, 5]
    assert len(spans) == len(items)
    first_round_end = max(end for program, _, end in spans[:3])
    assert sorted(p for p, _, _ in spans[:3]) == ["a", "b", "c"]  # one call of each program first
    assert all(start >= first_round_end for _, start, _ in spans[3:])
    for program, start, end in spans[:3]:  # nothing overlaps a program's first (compiling) call
        assert all(p != program or s >= end for p, s, _ in spans[3:])
