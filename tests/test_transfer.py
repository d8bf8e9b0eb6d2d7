import dataclasses

import jax
import numpy as np
import pytest

import cflow_jax as cj
from cflow_jax.emissions.base import HMMConfig
from cflow_jax.transfer import DEFAULT_COVARIANCE_FLOOR, default_log_prob_threshold, traverse_source_states, traverse_states

LOG_2PI = np.log(2 * np.pi)


def two_state_source():
    """Two unit-covariance states at (0, 0) and (10, 0)."""
    return cj.gaussian_hmm([0.9, 0.1], [[0.8, 0.2], [0.1, 0.9]], [[0.0, 0.0], [10.0, 0.0]], [np.eye(2), np.eye(2)])


def covariances_x(model):
    """Covariances in the data's units."""
    s = np.asarray(model.scale, np.float64)
    return np.asarray(model.emission.covariances, np.float64) * s[None, :, None] * s[None, None, :]


def means_x(model):
    return np.asarray(model.emission.means, np.float64) * np.asarray(model.scale) + np.asarray(model.shift)


# Worked by hand, alpha = 0.3, threshold = -6 (log N of a unit Gaussian at distance 1 is
# -0.5 - log 2 pi = -2.34; at distance sqrt(50) it is -25 - log 2 pi = -26.8):
#  demo 0, kf (1, 0): state 0, -2.34 >= -6 -> update
#      mu0 = 0 + 0.3 (1 - 0) = (0.3, 0); mu0 - kf = (-0.7, 0) -> outer diag(0.49, 0)
#      Z0 = I + 0.3 (diag(0.49, 0) - I) = diag(0.847, 0.7)
#  demo 0, kf (5, 5): best is state 1 at -26.8 < -6 -> new state 2
#      mu2 = (5, 5), Z2 = mean(Z0, Z1) = diag((0.847 + 1) / 2, (0.7 + 1) / 2) = diag(0.9235, 0.85)
#  demo 0, kf (10, 1): state 1 at -2.34 -> update
#      mu1 = (10, 0.3), mu1 - kf = (0, -0.7) -> Z1 = diag(0.7, 0.847)
#  demo 1, kf (5, 5.5): state 2 (the new one): Mahalanobis^2 = 0.25 / 0.85 = 0.294,
#      log N = -0.147 - log 2 pi - log(0.9235 * 0.85) / 2 = -1.86 >= -6 -> update
#      mu2 = (5, 5 + 0.3 * 0.5) = (5, 5.15); mu2 - kf = (0, -0.35) -> outer diag(0, 0.1225)
#      Z2 = diag(0.9235 * 0.7, 0.85 * 0.7 + 0.3 * 0.1225) = diag(0.64645, 0.63175)
TARGET = [np.array([[1.0, 0.0], [5.0, 5.0], [10.0, 1.0]]), np.array([[5.0, 5.5]])]
EXPECTED_MEANS = np.array([[0.3, 0.0], [10.0, 0.3], [5.0, 5.15]])
EXPECTED_COVS = np.array([np.diag([0.847, 0.7]), np.diag([0.7, 0.847]), np.diag([0.64645, 0.63175])])


def test_traverse_states_hand_worked_example():
    res = traverse_states([[0.0, 0.0], [10.0, 0.0]], [np.eye(2), np.eye(2)], TARGET, alpha=0.3, log_prob_threshold=-6.0)
    assert res.events == [(0, 0, 0, "update"), (0, 1, 2, "new"), (0, 2, 1, "update"), (1, 0, 2, "update")]
    np.testing.assert_allclose(res.means, EXPECTED_MEANS, atol=1e-12)
    np.testing.assert_allclose(res.covariances, EXPECTED_COVS, atol=1e-12)
    assert res.num_source_states == 2


def test_traverse_states_demo_order_is_the_thesis_literal_variant():
    # Two novel keyframes in one demo: per keyframe, the second joins the state the first
    # opened; per demo (log-probs computed once at the demo's start) each opens its own.
    demo = [np.array([[5.0, 5.0], [5.0, 5.5]])]
    kw = dict(alpha=0.3, log_prob_threshold=-6.0)
    by_kf = traverse_states([[0.0, 0.0], [10.0, 0.0]], [np.eye(2), np.eye(2)], demo, assign="keyframe", **kw)
    by_demo = traverse_states([[0.0, 0.0], [10.0, 0.0]], [np.eye(2), np.eye(2)], demo, assign="demo", **kw)
    assert [e[3] for e in by_kf.events] == ["new", "update"] and len(by_kf.means) == 3
    assert [e[3] for e in by_demo.events] == ["new", "new"] and len(by_demo.means) == 4
    # the second new state's covariance is the mean over the three states then present
    np.testing.assert_allclose(by_demo.covariances[3], np.eye(2), atol=1e-12)


def test_state_traversal_transfer_model(rng):
    source = two_state_source()
    target = TARGET + [np.array([[0.2, 0.1], [5.1, 5.2], [9.8, 0.4]])]
    # the last demo moves the states again; compute what the traversal gives and compare
    expected = traverse_states([[0.0, 0.0], [10.0, 0.0]], [np.eye(2), np.eye(2)], target, 0.3, -6.0, covariance_floor=DEFAULT_COVARIANCE_FLOOR)
    model = cj.state_traversal_transfer(source, target, alpha=0.3, log_prob_threshold=-6.0, key=jax.random.PRNGKey(0))
    assert model.num_states == 3 and isinstance(model.config, cj.GaussianHMMConfig)
    np.testing.assert_allclose(means_x(model), expected.means, atol=1e-5)
    np.testing.assert_allclose(covariances_x(model), expected.covariances, atol=1e-5)
    # the first two demos alone reproduce the hand-worked numbers (the thesis' update: no floor)
    model2 = cj.state_traversal_transfer(source, TARGET, alpha=0.3, log_prob_threshold=-6.0, covariance_floor=0.0)
    np.testing.assert_allclose(means_x(model2), EXPECTED_MEANS, atol=1e-5)
    np.testing.assert_allclose(covariances_x(model2), EXPECTED_COVS, atol=1e-5)
    # Baum-Welch learned valid probabilities and never decreased the likelihood
    for p in (model.initial_probs, model.end_probs):
        assert float(np.sum(p)) == pytest.approx(1.0, abs=1e-5)
    np.testing.assert_allclose(np.asarray(model.transition_matrix).sum(1), 1.0, atol=1e-5)
    trace = np.asarray(model.info.trace)[: int(model.info.iterations)]
    assert int(model.info.iterations) >= 2 and np.all(np.diff(trace) >= -1e-4)
    # the demos go 0 -> 2 -> 1: Baum-Welch finds it
    a = np.asarray(model.transition_matrix)
    assert a[0, 2] > 0.5 and a[2, 1] > 0.5 and float(model.initial_probs[0]) > 0.5 and float(model.end_probs[1]) > 0.5


def test_transfer_undoes_the_source_standardisation(rng):
    # a source fitted by EM standardises the data; the traversal runs in the data's units
    seqs = [np.array([[100.0, -50.0], [110.0, -40.0], [120.0, -30.0]]) + rng.normal(scale=1.0, size=(3, 2)) for _ in range(6)]
    source = cj.fit(cj.GaussianHMMConfig(num_states=3, max_iters=20), seqs, jax.random.PRNGKey(0))
    assert not np.allclose(np.asarray(source.scale), 1.0)
    target = [np.array([[101.0, -49.0], [112.0, -39.0], [150.0, 0.0]])]
    m_x, c_x = means_x(source), covariances_x(source)
    thr = default_log_prob_threshold(m_x, c_x)
    expected = traverse_states(m_x, c_x, target, 0.3, thr, covariance_floor=DEFAULT_COVARIANCE_FLOOR)
    assert [e[3] for e in expected.events] == ["update", "update", "new"]
    model = cj.state_traversal_transfer(source, target)  # default threshold
    np.testing.assert_allclose(means_x(model), expected.means, rtol=1e-5, atol=1e-3)
    np.testing.assert_allclose(covariances_x(model), expected.covariances, rtol=1e-4, atol=1e-3)
    np.testing.assert_array_equal(np.asarray(model.shift), np.asarray(source.shift))  # source's standardisation
    assert model.num_states == 4


def test_default_threshold_is_the_99_percent_contour_of_the_broadest_state():
    # chi2.ppf(0.99, 2) = -2 log 0.01 = 9.2103; broadest state: covariance 4 I, log det(2 pi Z) = 2 log(8 pi)
    thr = default_log_prob_threshold([[0.0, 0.0], [5.0, 0.0]], [np.eye(2), 4 * np.eye(2)], coverage=0.99)
    assert thr == pytest.approx(np.log(0.01) - np.log(8 * np.pi), rel=1e-9)
    # the default coverage, 0.99999: chi2.ppf = -2 log 1e-5 in D = 2
    assert default_log_prob_threshold([[0.0, 0.0], [5.0, 0.0]], [np.eye(2), 4 * np.eye(2)]) == pytest.approx(np.log(1e-5) - np.log(8 * np.pi), rel=1e-9)


def test_transfer_errors():
    source = two_state_source()

    @dataclasses.dataclass(frozen=True)
    class OtherConfig(HMMConfig):
        pass

    with pytest.raises(ValueError, match="Gaussian HMM source"):
        cj.state_traversal_transfer(source.replace(config=OtherConfig(num_states=2)), TARGET)
    with pytest.raises(ValueError, match="alpha"):
        cj.state_traversal_transfer(source, TARGET, alpha=1.5)
    with pytest.raises(ValueError, match="features but the model"):
        cj.state_traversal_transfer(source, [np.zeros((3, 3))])
    with pytest.raises(ValueError, match="assign"):
        cj.state_traversal_transfer(source, TARGET, assign="batch")
    with pytest.raises(ValueError, match="covariance_floor must lie in"):
        cj.state_traversal_transfer(source, TARGET, covariance_floor=1.5)
    with pytest.raises(ValueError, match="transitions must be one of"):
        cj.state_traversal_transfer(source, TARGET, transitions="keep")


def relative_eigenvalues(cov, ref):
    """Eigenvalues of L^-1 cov L^-T, ref = L L^T."""
    chol = np.linalg.cholesky(ref)
    w = np.linalg.solve(chol, np.linalg.solve(chol, cov).T).T
    return np.linalg.eigvalsh(0.5 * (w + w.T))


@pytest.mark.parametrize("floor", [0.2, 0.5, 0.9])
def test_the_floor_keeps_every_traversed_covariance_above_it(floor):
    rng = np.random.default_rng(int(floor * 10))
    a = rng.normal(size=(3, 3, 3))
    covs = a @ np.swapaxes(a, 1, 2) + 0.1 * np.eye(3)
    means = rng.normal(scale=5.0, size=(3, 3))
    # keyframes along one direction near each state: the thesis' update shrinks the others
    seqs = [means[rng.integers(3)] + np.outer(rng.normal(size=6), [1.0, 0.0, 0.0]) for _ in range(8)]
    kw = dict(alpha=0.4, log_prob_threshold=-np.inf)
    floored = traverse_states(means, covs, seqs, covariance_floor=floor, **kw)
    thesis = traverse_states(means, covs, seqs, **kw)
    assert len(floored.means) == 3  # -inf: no new state
    lows = [relative_eigenvalues(z, ref).min() for z, ref in zip(floored.covariances, covs)]
    assert min(lows) >= floor - 1e-9
    assert all(np.linalg.eigvalsh(z).min() > 0 for z in floored.covariances)
    # control arm: without the floor some state shrinks below it
    assert min(relative_eigenvalues(z, ref).min() for z, ref in zip(thesis.covariances, covs)) < floor


def test_new_states_keep_a_floor_relative_to_the_covariance_they_opened_with():
    source = two_state_source()
    far = [np.array([[50.0, 50.0]] + [[50.0 + d, 50.0] for d in (0.5, -0.5, 0.3, -0.3, 0.1)])]
    res = traverse_source_states(source, far, alpha=0.5, log_prob_threshold=-6.0, covariance_floor=0.5)
    assert res.events[0][3] == "new" and all(e[3] == "update" for e in res.events[1:])
    # opened with the mean of the two unit covariances: I; the y direction never moves
    assert relative_eigenvalues(res.covariances[2], np.eye(2)).min() == pytest.approx(0.5, abs=1e-9)


def test_thresholds_minus_and_plus_infinity():
    source = two_state_source()
    keyframes = sum(len(t) for t in TARGET)
    none_new = cj.state_traversal_transfer(source, TARGET, log_prob_threshold=-np.inf)
    all_new = cj.state_traversal_transfer(source, TARGET, log_prob_threshold=np.inf)
    assert none_new.num_states == 2 and all_new.num_states == 2 + keyframes
    res = traverse_source_states(source, TARGET, log_prob_threshold=np.inf)
    assert [e[3] for e in res.events] == ["new"] * keyframes


def test_drop_transitions_forgets_the_source_and_mix_does_not():
    source = two_state_source()
    other = cj.gaussian_hmm([0.2, 0.8], [[0.3, 0.7], [0.6, 0.4]], [[0.0, 0.0], [10.0, 0.0]], [np.eye(2), np.eye(2)])
    kw = dict(log_prob_threshold=-6.0, max_iters=3, key=0)
    dropped = [cj.state_traversal_transfer(m, TARGET, transitions="drop", **kw) for m in (source, other)]
    mixed = [cj.state_traversal_transfer(m, TARGET, transitions="mix", **kw) for m in (source, other)]
    # trace[0]: the log-likelihood of Baum-Welch's starting model on the target
    start = lambda m: float(m.info.trace[0])  # noqa: E731
    assert start(dropped[0]) == pytest.approx(start(dropped[1]), abs=1e-6)
    assert abs(start(mixed[0]) - start(mixed[1])) > 1e-2
    uniform = cj.log_likelihood(dropped[0].replace(log_transition=dropped[0].log_transition * 0 - np.log(3),
                                                   log_initial=dropped[0].log_initial * 0 - np.log(3),
                                                   log_end=dropped[0].log_end * 0 - np.log(3)), TARGET)
    assert start(dropped[0]) == pytest.approx(float(np.mean(uniform)), abs=1e-5)
    # "drop" is the default
    default = cj.state_traversal_transfer(source, TARGET, **kw)
    assert start(default) == pytest.approx(start(dropped[0]), abs=1e-7)


def test_transfer_with_more_states_than_target_keyframes():
    # Emissions are frozen, so K' larger than the target's keyframes is fine.
    model = cj.state_traversal_transfer(two_state_source(), [np.array([[50.0, 50.0]])], log_prob_threshold=-6.0)
    assert model.num_states == 3 and int(model.info.iterations) >= 1


# ----------------------------------------------------------------- fine-tune


def arc(rng, n, shift):
    t = np.linspace(0, 1, n)
    return np.stack([np.cos(3 * t), np.sin(3 * t)], 1) + shift + 0.05 * rng.normal(size=(n, 2))


def test_fine_tune_starts_from_the_source(rng):
    source_demos = [arc(rng, 6, 0.0) for _ in range(8)]
    target = cj.Demos.from_sequences([arc(rng, 6, 0.4) for _ in range(3)])
    source = cj.fit(cj.GaussianHMMConfig(num_states=3), source_demos, jax.random.PRNGKey(0))
    one = cj.fine_tune(source, target, key=jax.random.PRNGKey(1), max_iters=1)
    assert int(one.info.iterations) == 1
    # the first trace value is the source's own mean log-likelihood on the target demos
    assert float(one.info.trace[0]) == pytest.approx(float(np.mean(cj.log_likelihood(source, target))), rel=1e-5, abs=1e-4)
    np.testing.assert_array_equal(np.asarray(one.shift), np.asarray(source.shift))
    np.testing.assert_array_equal(np.asarray(one.scale), np.asarray(source.scale))
    # a from-scratch fit on the target would start elsewhere
    scratch = cj.fit(cj.GaussianHMMConfig(num_states=3, max_iters=1), target, jax.random.PRNGKey(1))
    assert abs(float(scratch.info.trace[0]) - float(one.info.trace[0])) > 1e-2

    tuned = cj.fine_tune(source, target, key=jax.random.PRNGKey(1))
    assert float(np.mean(cj.log_likelihood(tuned, target))) > float(np.mean(cj.log_likelihood(source, target))) + 1.0


def test_fine_tune_freeze_transitions(rng):
    source = cj.fit(cj.GaussianHMMConfig(num_states=3), [arc(rng, 6, 0.0) for _ in range(8)], jax.random.PRNGKey(0))
    target = [arc(rng, 6, 0.4) for _ in range(3)]
    tuned = cj.fine_tune(source, target, freeze_transitions=True, max_iters=5)
    np.testing.assert_array_equal(np.asarray(tuned.log_transition), np.asarray(source.log_transition))
    np.testing.assert_array_equal(np.asarray(tuned.log_initial), np.asarray(source.log_initial))
    assert not np.allclose(np.asarray(tuned.emission.means), np.asarray(source.emission.means))
    with pytest.raises(ValueError, match="features but the model"):
        cj.fine_tune(source, [np.zeros((4, 5))])


def test_a_larger_coverage_opens_fewer_states():
    source = two_state_source()
    # keyframes at growing distances from state 0: 2.0 is inside the 99.9 % contour (radius 3.7) but not the 80 % one (1.8)
    target = [np.array([[d, 0.0] for d in (0.5, 1.0, 2.0, 3.0, 4.5)])]
    opened = {c: sum(e[3] == "new" for e in traverse_source_states(source, target, coverage=c, covariance_floor=0.0).events)
              for c in (0.8, 0.99, 0.999)}
    assert opened[0.8] > opened[0.99] >= opened[0.999]
    with pytest.raises(ValueError, match="coverage must lie in"):
        cj.state_traversal_transfer(source, target, coverage=1.0)


def test_a_cflowhmm_source_traverses_through_its_gaussian_affine_layer():
    from cflow_jax.fitting.flow_start import from_gaussian_hmm
    from cflow_jax.transfer.traversable import state_gaussians

    gaussian = two_state_source()
    cfg = cj.CFlowHMMConfig(num_states=2, num_layers=2, hidden_width=8, hidden_layers=1, m_step_steps=2, capacity="fixed")
    flow = from_gaussian_hmm(cfg, gaussian, key=0)
    kw = dict(alpha=0.3, log_prob_threshold=-6.0, key=0, max_iters=5, covariance_floor=0.0)  # the thesis' update
    moved = cj.state_traversal_transfer(flow, TARGET, **kw)
    assert isinstance(moved.config, cj.CFlowHMMConfig) and moved.num_states == 3
    means, covs = state_gaussians(moved)
    # the hand-worked numbers of the Gaussian source (cj.gaussian_hmm: shift 0, scale 1)
    np.testing.assert_allclose(means, EXPECTED_MEANS, atol=1e-5)
    np.testing.assert_allclose(covs, EXPECTED_COVS, atol=1e-5)
    # couplings still the identity: the transferred flow is the transferred Gaussian HMM
    reference = cj.state_traversal_transfer(gaussian, TARGET, **kw)
    np.testing.assert_allclose(cj.log_likelihood(moved, TARGET), cj.log_likelihood(reference, TARGET), rtol=1e-4)
    # the new state's coupling code row is copied from a source state's
    c_in = np.asarray(moved.emission.couplings.c_in)
    assert c_in.shape[-2] == 3 and any(np.array_equal(c_in[..., 2, :], c_in[..., j, :]) for j in (0, 1))


def test_sources_without_gaussian_states_are_refused():
    cfg = cj.CFlowHMMConfig(num_states=2, base="standard", num_layers=2, hidden_width=8, m_step_steps=2, capacity="fixed", max_iters=2)
    rng = np.random.default_rng(0)
    flow = cj.fit(cfg, [rng.normal(size=(5, 2)) for _ in range(3)])
    with pytest.raises(ValueError, match="base='gaussian_init'.*fine_tune"):
        cj.state_traversal_transfer(flow, TARGET)
