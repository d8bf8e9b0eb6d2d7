import numpy as np
import pytest

import cflow_jax as cj

T, F = True, False


def test_hand_computed_f1_and_macro_f1():
    y_true = [T, T, T, F, F]
    y_pred = [T, F, T, T, F]
    # success class: TP = 2, FP = 1, FN = 1 -> 4 / 6
    assert cj.metrics.f1(y_true, y_pred) == pytest.approx(2 / 3)
    # failure class: TP = 1 (index 4), FP = 1 (index 1), FN = 1 (index 3) -> 2 / 4
    assert cj.metrics.f1(y_true, y_pred, positive=False) == pytest.approx(0.5)
    assert cj.metrics.macro_f1(y_true, y_pred) == pytest.approx((2 / 3 + 0.5) / 2)
    assert cj.metrics.accuracy(y_true, y_pred) == pytest.approx(3 / 5)


def test_confusion_layout():
    y_true = [T, T, T, F, F]
    y_pred = [T, F, T, T, F]
    # rows = true (False, True), columns = predicted (False, True): [[TN, FP], [FN, TP]]
    np.testing.assert_array_equal(cj.metrics.confusion(y_true, y_pred), [[1, 1], [1, 2]])


def test_perfect_and_zero_division():
    assert cj.metrics.macro_f1([T, F, T], [T, F, T]) == 1.0
    # one class only: the absent class gets F1 = 0 (zero_division=0)
    assert cj.metrics.f1([T, T], [T, T], positive=False) == 0.0
    assert cj.metrics.macro_f1([T, T], [T, T]) == 0.5
    assert cj.metrics.macro_f1([T, F], [F, T]) == 0.0
    # integer 0/1 labels read as booleans
    assert cj.metrics.macro_f1([1, 0, 1], [1, 0, 0]) == cj.metrics.macro_f1([T, F, T], [T, F, F])


def test_matches_sklearn(rng):
    from sklearn import metrics as sklearn_metrics
    for _ in range(20):
        y_true = rng.random(15) < 0.5
        y_pred = rng.random(15) < 0.5
        expected = sklearn_metrics.f1_score(y_true, y_pred, average="macro", labels=[False, True], zero_division=0)
        assert cj.metrics.macro_f1(y_true, y_pred) == pytest.approx(expected)
        np.testing.assert_array_equal(
            cj.metrics.confusion(y_true, y_pred), sklearn_metrics.confusion_matrix(y_true, y_pred, labels=[False, True])
        )


def test_errors():
    with pytest.raises(ValueError, match="same length"):
        cj.metrics.macro_f1([T, F], [T])
    with pytest.raises(ValueError, match="boolean"):
        cj.metrics.macro_f1([0, 2], [0, 1])
    with pytest.raises(ValueError, match="empty"):
        cj.metrics.f1([], [])
    with pytest.raises(ValueError, match="1-D"):
        cj.metrics.confusion([[T]], [[T]])


def test_roc_auc_matches_sklearn(rng):
    from sklearn import metrics as sklearn_metrics

    for trial in range(30):
        n = int(rng.integers(2, 40))
        y_true = rng.random(n) < 0.5
        y_true[0], y_true[1] = True, False
        scores = rng.normal(size=n) + 0.7 * y_true
        if trial % 3 == 0:
            scores = np.round(scores)  # many ties
        assert cj.metrics.roc_auc(y_true, scores) == pytest.approx(sklearn_metrics.roc_auc_score(y_true, scores), abs=1e-12)
    assert cj.metrics.roc_auc([T, T, F], [3.0, 2.0, 1.0]) == 1.0
    assert cj.metrics.roc_auc([T, F], [1.0, 1.0]) == 0.5
    assert cj.metrics.roc_auc([1, 0, 0], [0.0, 1.0, 2.0]) == 0.0


def test_best_threshold_macro_f1(rng):
    # separable scores: some threshold is perfect, whatever the fitted monitor picked
    assert cj.metrics.best_threshold_macro_f1([T, T, F, F], [5.0, 4.0, -1.0, -2.0]) == 1.0
    # brute force over a fine grid of thresholds
    for _ in range(10):
        y_true = rng.random(20) < 0.5
        scores = rng.normal(size=20) + y_true
        grid = np.r_[np.linspace(scores.min() - 1, scores.max() + 1, 4001), scores]
        brute = max(cj.metrics.macro_f1(y_true, scores >= c) for c in grid)
        assert cj.metrics.best_threshold_macro_f1(y_true, scores) == pytest.approx(brute)
        assert cj.metrics.best_threshold_macro_f1(y_true, scores) >= cj.metrics.macro_f1(y_true, scores >= 0)


def test_score_metric_errors():
    with pytest.raises(ValueError, match="both classes"):
        cj.metrics.roc_auc([T, T], [1.0, 2.0])
    with pytest.raises(ValueError, match="one value per label"):
        cj.metrics.roc_auc([T, F], [1.0])
    with pytest.raises(ValueError, match="finite"):
        cj.metrics.best_threshold_macro_f1([T, F], [np.nan, 1.0])
