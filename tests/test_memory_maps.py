"""The guard that keeps a long process under the kernel's memory-map limit (cflow_jax._utils.memory_maps)."""

import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import cflow_jax as cj
from cflow_jax._utils import memory_maps as _memory_maps

pytestmark = pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc (Linux only)")


def test_map_usage_counts_this_process():
    count, limit = _memory_maps.map_usage()
    assert 0 < count < limit
    with open("/proc/self/maps") as f:
        assert abs(len(f.readlines()) - count) < 50


def test_release_clears_compiled_programs_only_when_crowded():
    @jax.jit
    def double(x):
        return 2 * x

    double(jnp.ones(3))
    assert double._cache_size() == 1
    assert not _memory_maps.release_if_crowded(fraction=1.0)
    assert double._cache_size() == 1
    assert _memory_maps.release_if_crowded(fraction=0.0)
    assert double._cache_size() == 0
    np.testing.assert_array_equal(np.asarray(double(jnp.ones(3))), 2.0)


def test_clearing_unmaps_compiled_code_and_fits_are_unchanged(rng, monkeypatch):
    seqs = [rng.normal(size=(12, 2)) + np.linspace(0, 3, 12)[:, None] for _ in range(4)]
    cfg = cj.GaussianHMMConfig(num_states=3, max_iters=5)
    first = cj.fit(cfg, seqs)
    for k in (2, 4):
        cj.fit(cfg.replace(num_states=k), seqs)
    before, _ = _memory_maps.map_usage()
    jax.clear_caches()
    import gc

    gc.collect()
    after, _ = _memory_maps.map_usage()
    assert after < before
    # fit clears the caches itself when the process is crowded (here: always).
    monkeypatch.setattr(_memory_maps, "DEFAULT_FRACTION", 0.0)
    calls = []
    real = jax.clear_caches
    monkeypatch.setattr(jax, "clear_caches", lambda: (calls.append(1), real()))
    again = cj.fit(cfg, seqs)
    assert calls
    np.testing.assert_array_equal(np.asarray(again.info.trace), np.asarray(first.info.trace))
