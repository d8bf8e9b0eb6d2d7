"""Small concrete arrays between host and device: the values of jnp.asarray and jax's indexing, no program compiled."""

import chex
import jax
import jax.numpy as jnp
import numpy as np
from absl.testing import absltest

from cflow_jax._utils.host_arrays import take, take_tree, to_device


def _compiles(fn):
    """(fn(), number of XLA backend compilations it ran)."""
    events = []

    def listener(event, duration, **kwargs):
        if event == "/jax/core/compile/backend_compile_duration":
            events.append(duration)

    jax.monitoring.register_event_duration_secs_listener(listener)
    try:
        out = fn()
    finally:
        jax.monitoring.unregister_event_duration_listener(listener)
    return out, len(events)


class TakeTest(chex.TestCase):
    @chex.variants(with_jit=True, without_jit=True)
    def test_take_equals_jax_indexing(self):
        a = jnp.arange(24.0, dtype=jnp.float32).reshape(4, 3, 2)
        for index in ((1, 2), np.array([3, 0, 3]), 2, np.array([True, False, True, False])):
            got = self.variant(lambda x, index=index: take(x, index))(a)
            chex.assert_trees_all_equal(got, a[index])
            chex.assert_type(got, jnp.float32)

    def test_concrete_cpu_arrays_compile_nothing_and_stay_jax_arrays(self):
        tree = {"w": jnp.ones((5, 7, 3)), "b": jnp.arange(35, dtype=jnp.int32).reshape(5, 7)}
        out, compiles = _compiles(lambda: take_tree(tree, (4, 6)))
        assert compiles == 0
        assert isinstance(out["w"], jax.Array) and out["w"].shape == (3,) and out["b"].dtype == jnp.int32
        assert int(out["b"]) == 34

    def test_to_device_is_jnp_asarray_without_a_program(self):
        for a, dtype in ((np.linspace(0, 1, 7), None), (np.arange(5, dtype=np.int64), None), (np.ones((2, 3)), np.float32), (2.5, None)):
            got, compiles = _compiles(lambda: to_device(a, dtype))
            want = jnp.asarray(a, dtype)
            assert compiles == 0 and isinstance(got, jax.Array)
            chex.assert_trees_all_equal(got, want)
            assert got.dtype == want.dtype

    def test_numpy_stays_numpy(self):
        a = np.arange(6).reshape(3, 2)
        out = take(a, np.array([2, 0]))
        assert isinstance(out, np.ndarray)
        np.testing.assert_array_equal(out, a[[2, 0]])


if __name__ == "__main__":
    absltest.main()
