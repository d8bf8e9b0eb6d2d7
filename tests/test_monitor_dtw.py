"""The DTW columns (cflow_jax.monitor.dtw): keyframe steps against the whole-sequence recursion, out-of-fold
rows, streaming and checkpoints."""

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import cflow_jax as cj
from cflow_jax.monitor import dtw
from cflow_jax.monitor import features as mf
from test_monitor import CONFIG, skill_sets


def _standardised(demos, shift, scale):
    x, lengths = np.asarray(demos.x, np.float64), np.asarray(demos.lengths)
    mask = np.arange(x.shape[1])[None, :, None] < lengths[:, None, None]
    return np.where(mask, (x - shift) / scale, 0.0), lengths


def _brute_force(test, positives, negatives):
    """(T_max, R, 3) [-closed to successes, closed to failures, -open end to successes] of every prefix, by
    the cell-by-cell recursion on whole sequences (open end: the minimum over every prefix of every success)."""
    shift, scale = dtw.standardisation(positives)
    zt, lt = _standardised(test, shift, scale)
    zp, lp = _standardised(positives, shift, scale)
    zn, ln = _standardised(negatives, shift, scale)
    out = []
    for t in range(1, zt.shape[1] + 1):
        lengths = np.minimum(lt, t)
        open_end = np.min([dtw.dtw_distances(zt, lengths, zp, np.minimum(lp, j)).min(1) for j in range(1, zp.shape[1] + 1)], axis=0)
        out.append(np.stack([-dtw.dtw_distances(zt, lengths, zp, lp).min(1), dtw.dtw_distances(zt, lengths, zn, ln).min(1), -open_end], 1))
    return np.stack(out)


@pytest.fixture(scope="module")
def data():
    d = skill_sets(11)
    model = cj.fit(CONFIG, d["train"], jax.random.PRNGKey(0))
    mon = cj.fit_monitor(model, d["train"], d["nm"], groups=(d["ids"], d["nm_ids"]), feature_set="dtw")
    return dict(d, model=model, mon=mon)


def test_every_prefix_equals_the_whole_sequence_recursion(data):
    model, train, nm = data["model"], data["train"], data["nm"]
    test = data["test"].concatenate(data["test_nm"])
    reference = mf.fit_reference(model, train, "dtw", negatives=nm)
    names = mf.feature_names("dtw")
    got = np.asarray(mf.prefix_features_of(model, reference, mf.prepare(model, test), "dtw"), np.float64)
    got = got[..., [names.index(c) for c in ("dtw_to_successes", "dtw_to_failures", "dtw_open_end")]]
    expected = _brute_force(test, train, nm)
    lengths = np.asarray(test.lengths)
    for t in range(test.max_length):
        rows = lengths > t
        np.testing.assert_allclose(got[rows, t], expected[t][rows], rtol=2e-5, atol=1e-4)
    # the open end never rises: an alarm on it latches
    for r, n in enumerate(lengths):
        assert np.all(np.diff(got[r, :n, 2]) <= 1e-6)


@given(st.integers(1, 6), st.integers(1, 7), st.integers(1, 5), st.integers(0, 10_000))
@settings(max_examples=25, deadline=None)
def test_one_row_per_keyframe_is_the_recursion_for_any_lengths(t_a, t_b, num_refs, seed):
    rng = np.random.default_rng(seed)
    x = rng.normal(size=(t_a, 2))
    refs = rng.normal(size=(num_refs, 7, 2))
    lengths = rng.integers(1, t_b + 1, size=num_refs)
    refs = np.where(np.arange(7)[None, :, None] < lengths[:, None, None], refs, 0.0)
    with jax.enable_x64(True):
        bank = dtw.SequenceBank(x=jnp.asarray(refs), lengths=jnp.asarray(lengths, jnp.int32), valid=jnp.ones(num_refs, bool),
                                shift=jnp.zeros(2, jnp.float64), scale=jnp.ones(2, jnp.float64))
        row = dtw.bank_start(bank)
        for t in range(t_a):
            row = dtw.bank_step(bank, row, jnp.asarray(x[t]))
        closed, _ = dtw.bank_distances(bank, row)
        np.testing.assert_allclose(np.asarray(closed), dtw.dtw_distances(x[None], [t_a], refs, lengths)[0], rtol=1e-10)


class BankStepVariantsTest(chex.TestCase):
    @chex.variants(with_jit=True, without_jit=True)
    def test_the_step_under_jit_and_without_it_in_float32(self):
        rng = np.random.default_rng(0)
        refs = rng.normal(size=(3, 5, 2))
        lengths = np.array([5, 3, 4])
        refs = np.where(np.arange(5)[None, :, None] < lengths[:, None, None], refs, 0.0)
        bank = dtw.SequenceBank(x=jnp.asarray(refs, jnp.float32), lengths=jnp.asarray(lengths, jnp.int32), valid=jnp.ones(3, bool),
                                shift=jnp.zeros(2, jnp.float32), scale=jnp.ones(2, jnp.float32))
        x = rng.normal(size=(4, 2)).astype(np.float32)
        step = self.variant(dtw.bank_step)
        row = dtw.bank_start(bank)
        for t in range(4):
            row = step(bank, row, jnp.asarray(x[t]))
            chex.assert_shape(row, (3, 6))
        closed, open_end = dtw.bank_distances(bank, row)
        np.testing.assert_allclose(np.asarray(closed, np.float64), dtw.dtw_distances(x[None], [4], refs, lengths)[0], rtol=1e-5)
        assert np.all(np.asarray(open_end) <= np.asarray(closed) + 1e-6)


def test_padded_banks_change_no_column(data):
    model, train, nm = data["model"], data["train"], data["nm"]
    reference = mf.fit_reference(model, train, "dtw", negatives=nm)
    wider = mf.fit_reference(model, train[np.arange(5)], "dtw", negatives=nm)  # fewer references: padded to the others
    padded = dtw.pad_banks([reference.successes, wider.successes])[1]
    assert padded.x.shape == reference.successes.x.shape and not np.asarray(padded.valid)[5:].any()
    test = mf.prepare(model, data["test"])
    a = mf.prefix_features_of(model, wider, test, "dtw")
    b = mf.prefix_features_of(model, wider.replace(successes=padded), test, "dtw")
    np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-6)


def test_cross_fitted_rows_are_out_of_fold(data):
    """A training success's distance to the successes is measured against the other folds' only (never 0 to itself)."""
    mon, train, nm, ids = data["mon"], data["train"], data["nm"], data["ids"]
    names = mf.feature_names("dtw")
    rows = np.asarray(mon.info.features, np.float64)[: len(train)]
    folds = np.asarray(mon.info.folds)[: len(train)]
    for fold in np.unique(folds):
        held, kept = folds == fold, folds != fold
        expected = _brute_force(train[np.flatnonzero(held)], train[np.flatnonzero(kept)], nm[np.flatnonzero(np.asarray(mon.info.folds)[len(train):] != fold)])
        last = expected[np.asarray(train.lengths)[held] - 1, np.arange(held.sum())]
        np.testing.assert_allclose(rows[held][:, names.index("dtw_to_successes")], last[:, 0], rtol=2e-5, atol=1e-4)
    assert np.all(rows[:, names.index("dtw_to_successes")] < -1e-3)


def test_a_dtw_monitor_streams_its_offline_verdict_and_survives_a_reload(data, tmp_path):
    mon = data["mon"]
    demos = data["test"].concatenate(data["test_nm"])
    stream = mon.stream()
    last = []
    for seq in demos.to_sequences():
        stream.reset()
        last.append([stream.step(x) for x in seq][-1].p_success)
    p = np.asarray(mon.predict_proba(demos))
    np.testing.assert_allclose(last, p, atol=1e-5)
    cj.save(mon, tmp_path / "mon")
    again = cj.load(tmp_path / "mon")
    np.testing.assert_array_equal(np.asarray(again.predict_proba(demos)), p)
    y = np.r_[np.ones(len(data["test"]), bool), np.zeros(len(data["test_nm"]), bool)]
    assert cj.metrics.roc_auc(y, p) >= 0.8  # stops at 50-80 % are far from every success
