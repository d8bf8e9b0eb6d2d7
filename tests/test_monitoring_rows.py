"""The rows beside the thesis' monitors in the monitoring experiment: the library's default
monitor and the 1-NN DTW baseline, each recomputed through its public entry point."""

import jax
import numpy as np
import pytest

import cflow_jax as cj
from cflow_jax.experiments.knn_dtw import fit_knn_dtw
from cflow_jax.experiments.monitoring import MonitoringProtocol, run_unit
from cflow_jax.experiments.monitoring_report import OVERVIEW_FIGURE, family_table, summarize, write_outputs
from cflow_jax.experiments.store import ResultStore
from cflow_jax.fitting import training

FAMILY = "detour"
PROTOCOL = MonitoringProtocol(shapes=("Angle",), models=("hmm", "knn-dtw", "kernel-ridge"), num_states=(3,), repeats=1,
                              near_miss_families=(FAMILY,))


@pytest.fixture(scope="module")
def split():
    """Repeat 0's split, drawn as run_unit draws it."""
    k_data, k_split = jax.random.split(jax.random.PRNGKey(0))
    data = cj.datasets.lasa_keyframes("Angle", k_data, near_miss=FAMILY)
    return cj.datasets.train_test_split(data, k_split, 0.3)


@pytest.fixture(scope="module")
def units(split):
    """{kind: run_unit records} of repeat 0, with cj.fit refusing the training successes: the
    default monitor reuses the unit's fold models (a feature set may still fit other models, on
    the negatives)."""
    successes = {s.tobytes() for s in split[0].success.to_sequences()}
    fit = training.fit

    def no_refit(config, demos, *args, **kwargs):
        if all(s.tobytes() in successes for s in demos.to_sequences()):
            raise AssertionError("the default monitor refitted a fold model the unit already holds")
        return fit(config, demos, *args, **kwargs)

    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(training, "fit", no_refit)
        return {kind: run_unit("Angle", kind, 0, PROTOCOL) for kind in PROTOCOL.models}


def _scores(y, d):
    return {"f1": cj.metrics.macro_f1(y, d >= 0), "auc": cj.metrics.roc_auc(y, d), "best_f1": cj.metrics.best_threshold_macro_f1(y, d)}


def _labels(test):
    return np.r_[np.ones(len(test.success), bool), np.zeros(len(test.near_miss), bool)]


def test_knn_dtw_rows_equal_the_classifier_called_on_the_same_split(units, split):
    train, test = split
    y = _labels(test)
    rows = units["knn-dtw"]
    assert set(rows) == {3, "ensemble", "select"}
    for neg, negatives in (("nm", train.near_miss), ("reversed", train.success.reversed())):
        knn = fit_knn_dtw(train.success, negatives)
        d = np.r_[knn.decision_function(test.success), knn.decision_function(test.near_miss)]
        for name, want in _scores(y, d).items():
            for row in rows.values():  # no K: the same score in every row
                assert row[f"{FAMILY}/{neg}/2d/1nn-dtw/{name}"] == pytest.approx(want, abs=1e-12)
    assert 0.5 < rows[3][f"{FAMILY}/nm/2d/1nn-dtw/auc"] <= 1.0  # it sees the detours
    assert not any("in-sample" in m for m in rows[3])


def test_kernel_ridge_rows_equal_the_classifier_called_on_the_same_split(units, split):
    from cflow_jax.experiments.kernel_classifier import fit_kernel_ridge

    train, test = split
    y = _labels(test)
    rows = units["kernel-ridge"]
    classifier = fit_kernel_ridge(train.success, train.near_miss)
    d = np.r_[classifier.decision_function(test.success), classifier.decision_function(test.near_miss)]
    for name, want in _scores(y, d).items():
        assert all(row[f"{FAMILY}/nm/2d/kernel-ridge/{name}"] == pytest.approx(want, abs=1e-12) for row in rows.values())


def test_default_monitor_row_equals_fit_monitor_through_the_public_api(units, split):
    train, test = split
    y = _labels(test)
    model = cj.fit(cj.GaussianHMMConfig(num_states=3), train.success, key=0)
    rec = units["hmm"][3]
    mon = cj.fit_monitor(model, train.success, train.near_miss, groups=(train.success_ids, train.near_miss_ids))
    d = np.r_[np.asarray(mon.decision_function(test.success)), np.asarray(mon.decision_function(test.near_miss))]
    got = {name: rec[f"{FAMILY}/nm/2d/default/{name}"] for name in ("f1", "auc", "best_f1")}
    assert got == pytest.approx(_scores(y, d), abs=1e-6)
    assert not any("/reversed/2d/default/" in m for m in rec)
    assert "feature_set chosen per unit" in rec["default_monitor"] and f"predict_with={mon.predict_with!r}" in rec["default_monitor"]
    assert rec["default_evidence"][FAMILY] == mon.feature_set
    # the thesis' monitor of the same unit is still there, on the thesis' two features
    assert 0.0 <= rec[f"{FAMILY}/nm/2d/in-sample/f1"] <= 1.0
    assert set(units["hmm"]["ensemble"]) >= {f"{FAMILY}/nm/2d/default/f1", f"{FAMILY}/nm/2d/cross-fit-folds/f1"}


def test_a_fold_the_unit_lacks_is_fitted_by_hmmlearn_for_hmmlearn(split):
    from cflow_jax.experiments.baseline_rows import _fold_fitter
    from cflow_jax.experiments.models import fit_hmmlearn

    train, _ = split
    positives = train.success[np.flatnonzero(train.success_ids == train.success_ids[0])]
    got = _fold_fitter("hmmlearn", None, 2, [], 0)(0, positives)
    want = fit_hmmlearn(positives, 2, 0)
    np.testing.assert_array_equal(cj.emission_parameters(got)["means"], cj.emission_parameters(want)["means"])


def test_the_tables_and_the_figure_show_every_row(units, tmp_path):
    store = ResultStore(tmp_path)
    for kind, rows in units.items():
        for k, rec in rows.items():
            store.add({"shape": "Angle", "model": kind, "repeat": 0, "K": k}, rec)
    summary = summarize(store.records, PROTOCOL)
    table = family_table(summary, FAMILY)
    assert "| knn-dtw | 1nn-dtw |" in table and "| hmm | default |" in table and "| hmm | in-sample |" in table
    assert "| kernel-ridge | kernel-ridge |" in table
    assert "| knn-dtw | in-sample |" not in table and "| hmm | 1nn-dtw |" not in table
    write_outputs({**summary, "protocol": PROTOCOL.__dict__}, tmp_path, title="monitoring")
    text = (tmp_path / "table.md").read_text()
    assert text.split("\n")[2] == next(line for line in text.split("\n") if line.startswith("!["))  # the figure comes first
    assert f"({OVERVIEW_FIGURE})" in text and (tmp_path / OVERVIEW_FIGURE).exists()
    assert summary["default_monitor"] and summary["default_monitor"][0] in text
