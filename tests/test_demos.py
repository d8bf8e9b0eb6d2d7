import numpy as np
import pytest

import cflow_jax as cj


def test_from_sequences_pads_and_records_lengths(rng):
    seqs = [rng.normal(size=(n, 3)) for n in (4, 1, 6)]
    d = cj.Demos.from_sequences(seqs)
    assert d.x.shape == (3, 6, 3) and list(np.asarray(d.lengths)) == [4, 1, 6]
    np.testing.assert_allclose(np.asarray(d.x)[0, :4], seqs[0], rtol=1e-6)
    np.testing.assert_array_equal(np.asarray(d.x)[1, 1:], 0.0)
    assert len(d) == 3
    for a, b in zip(d.to_sequences(), seqs):
        np.testing.assert_allclose(a, b, rtol=1e-6)


def test_reversed_reverses_within_each_length(rng):
    seqs = [np.arange(8.0).reshape(4, 2), np.arange(4.0).reshape(2, 2)]
    r = cj.Demos.from_sequences(seqs).reversed()
    np.testing.assert_array_equal(np.asarray(r.x)[0], seqs[0][::-1])
    np.testing.assert_array_equal(np.asarray(r.x)[1, :2], seqs[1][::-1])
    np.testing.assert_array_equal(np.asarray(r.x)[1, 2:], 0.0)
    np.testing.assert_array_equal(np.asarray(r.reversed().x), np.asarray(cj.Demos.from_sequences(seqs).x))


def test_indexing(rng):
    d = cj.Demos.from_sequences([rng.normal(size=(n, 2)) for n in (2, 3, 4, 5)])
    assert len(d[1]) == 1 and int(d[1].lengths[0]) == 3
    assert list(np.asarray(d[np.array([3, 0])].lengths)) == [5, 2]
    assert list(np.asarray(d[np.array([True, False, True, False])].lengths)) == [2, 4]
    assert list(np.asarray(d[1:3].lengths)) == [3, 4]
    with pytest.raises(ValueError, match="selects no"):
        d[np.zeros(4, bool)]
    both = d[:2].concatenate(d[2:])
    np.testing.assert_array_equal(np.asarray(both.x), np.asarray(d.x))


def test_values_are_checked_once_per_array_and_padding_stays_checked():
    import jax.numpy as jnp

    from cflow_jax.data import demos as demos_module

    x = np.zeros((2, 4, 1))
    x[1, 3, 0] = np.nan  # in the padding of sequence 1 (length 2)
    padded_nan = cj.Demos(x=jnp.asarray(x), lengths=jnp.asarray([4, 2]))
    assert demos_module.as_demos(padded_nan) is padded_nan
    assert not demos_module._known_finite(padded_nan.x)  # not remembered: under other lengths the NaN is data
    with pytest.raises(ValueError, match="NaN or inf"):
        demos_module.as_demos(cj.Demos(x=padded_nan.x, lengths=jnp.asarray([4, 4])))
    finite = cj.Demos(x=jnp.ones((2, 4, 1)), lengths=jnp.asarray([4, 2]))
    assert not demos_module._known_finite(finite.x)
    demos_module.as_demos(finite)
    assert demos_module._known_finite(finite.x)  # jax arrays are immutable: not checked again
    assert demos_module._known_finite(cj.Demos.from_sequences([np.ones((3, 1))]).x)  # checked when built
    assert not demos_module._known_finite(np.ones((2, 4, 1)))  # numpy arrays can change
