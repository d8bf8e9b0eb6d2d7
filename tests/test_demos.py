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


def test_ids_travel_with_indexing_reversal_and_concatenation(rng):
    seqs = [rng.normal(size=(n, 2)) for n in (2, 3, 4, 5)]
    d = cj.Demos.from_sequences(seqs, ids=["a", "a", "b", "c"])
    assert d.num_demonstrations == 3 and "demonstrations=3" in repr(d)
    assert d[np.array([3, 0])].ids.tolist() == ["c", "a"]
    assert d[np.array([False, True, True, False])].ids.tolist() == ["a", "b"]
    assert d.reversed().ids.tolist() == d.ids.tolist()
    assert d[:2].concatenate(d[2:]).ids.tolist() == ["a", "a", "b", "c"]
    assert cj.Demos.from_concatenated(np.concatenate(seqs), [2, 3, 4, 5], ids=[7, 7, 8, 9]).ids.tolist() == [7, 7, 8, 9]
    assert d.with_ids(None).ids is None and d.with_ids([1, 2, 3, 4]).ids.tolist() == [1, 2, 3, 4]
    plain = cj.Demos.from_sequences(seqs)
    assert plain.ids is None and plain.num_demonstrations == 4 and plain[1:].ids is None
    with pytest.raises(ValueError, match="one batch carries demonstration ids"):
        d.concatenate(plain)
    with pytest.raises(ValueError, match=r"one demonstration id per sequence, shape \(4,\)"):
        cj.Demos.from_sequences(seqs, ids=[0, 1])
    with pytest.raises(ValueError, match="numbers or strings"):
        d.with_ids(np.array([1j, 2j, 3j, 4j]))


def test_ids_are_no_pytree_leaf_and_share_compiled_programs(rng):
    import jax

    seqs = [rng.normal(size=(n, 2)) for n in (2, 3)]
    a = cj.Demos.from_sequences(seqs, ids=[0, 1])
    b = cj.Demos.from_sequences(seqs, ids=["x", "x"])
    assert jax.tree_util.tree_leaves(a) == [a.x, a.lengths]
    assert jax.tree_util.tree_structure(a) == jax.tree_util.tree_structure(b) == jax.tree_util.tree_structure(a.with_ids(None))
    traces = []

    @jax.jit
    def total(demos):
        traces.append(demos.ids)
        return (demos.x.sum(-1) * demos.mask).sum()

    np.testing.assert_allclose(float(total(a)), float(total(b)), rtol=1e-6)
    assert traces == [None]  # one trace for both, and the traced Demos has no ids
    assert jax.tree_util.tree_map(lambda v: v, a).ids is None
    np.testing.assert_allclose(np.asarray(jax.vmap(lambda d: d.x.sum())(a)), np.asarray(a.x).sum((1, 2)), rtol=1e-6)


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
