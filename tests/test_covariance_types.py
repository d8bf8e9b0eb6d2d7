"""Covariance types of the Gaussian HMM: hmmlearn's scores, one EM step against numpy, the
types' structure through fitting, checkpoints, sweeps, transfer and the C-FlowHMM start."""

import functools
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.special import logsumexp

import cflow_jax as cj
from cflow_jax import transfer
from cflow_jax.emissions import gaussian
from cflow_jax.emissions.gaussian import COVARIANCE_TYPES
from cflow_jax.fitting import flow_start
from cflow_jax.transfer.traversal import traverse_states

K, D = 3, 3
LENGTHS = (7, 3, 12, 1)  # one set of sequence lengths: the scoring programs compile once per type


def hmmlearn_shaped(rng, covariance_type, k=K, d=D):
    """Random covariances in hmmlearn's shape of the type."""
    a = rng.normal(size=(k, d, d)) * 0.4
    full = a @ np.swapaxes(a, 1, 2) + 0.3 * np.eye(d)
    return {"full": full, "diag": rng.uniform(0.3, 2.0, (k, d)), "spherical": rng.uniform(0.3, 2.0, k), "tied": full[0]}[covariance_type]


def random_parameters(rng, covariance_type):
    init = rng.dirichlet(np.ones(K))
    trans = rng.dirichlet(np.ones(K) * 2, size=K) + 3 * np.eye(K)
    return init, trans / trans.sum(1, keepdims=True), rng.normal(scale=2.0, size=(K, D)), hmmlearn_shaped(rng, covariance_type)


def hmmlearn_model(covariance_type, init, trans, means, covars, **kwargs):
    from hmmlearn.hmm import GaussianHMM

    m = GaussianHMM(n_components=K, covariance_type=covariance_type, **kwargs)
    m.startprob_, m.transmat_, m.means_, m.covars_ = init, trans, means, covars
    return m


def ramps(rng, count=8, dim=D, offset=0.0):
    return [rng.normal(size=(n, dim)) * [1.0, 3.0, 0.5][:dim] + np.linspace(0, 4, n)[:, None] + offset for n in rng.integers(4, 9, size=count)]


def transfer_target():
    """Two target demos: one near the source's states (updates), one far from them (new states)."""
    return ramps(np.random.default_rng(2), count=1) + ramps(np.random.default_rng(3), count=1, offset=12.0)


def assert_structure(covs, covariance_type):
    """covs (K, D, D) have the type's structure (exactly: the M-step builds them so)."""
    off = covs * (1 - np.eye(covs.shape[-1]))
    if covariance_type in ("diag", "spherical"):
        np.testing.assert_array_equal(off, 0.0)
    if covariance_type == "spherical":
        diag = np.diagonal(covs, axis1=1, axis2=2)
        np.testing.assert_allclose(diag, diag[:, :1] * np.ones_like(diag), rtol=1e-6)
    if covariance_type == "tied":
        np.testing.assert_array_equal(covs, np.broadcast_to(covs[0], covs.shape))
    if covariance_type == "full":
        assert np.abs(off).max() > 1e-3 and not np.allclose(covs, covs[0])


@pytest.mark.parametrize("covariance_type", COVARIANCE_TYPES)
def test_scores_equal_hmmlearns(covariance_type, x64, rng):
    params = random_parameters(rng, covariance_type)
    model = cj.gaussian_hmm(*params, covariance_type=covariance_type)
    ref = hmmlearn_model(covariance_type, *params)
    seqs = [rng.normal(scale=3, size=(n, D)) for n in LENGTHS]
    np.testing.assert_allclose(cj.log_likelihood(model, seqs), [ref.score(s) for s in seqs], rtol=1e-9)
    post = np.asarray(cj.posteriors(model, seqs))
    for r, s in enumerate(seqs):
        np.testing.assert_allclose(post[r, : len(s)], ref.predict_proba(s), atol=1e-9)


def numpy_posteriors(log_init, log_trans, log_likes):
    """p(s_t | x) by forward-backward in log space. (K,), (K, K), (T, K) -> (T, K)."""
    alpha = np.empty_like(log_likes)
    beta = np.zeros_like(log_likes)
    alpha[0] = log_init + log_likes[0]
    for t in range(1, len(log_likes)):
        alpha[t] = logsumexp(alpha[t - 1][:, None] + log_trans, axis=0) + log_likes[t]
    for t in range(len(log_likes) - 2, -1, -1):
        beta[t] = logsumexp(log_trans + log_likes[t + 1] + beta[t + 1], axis=1)
    gamma = alpha + beta
    return np.exp(gamma - logsumexp(gamma, axis=1, keepdims=True))


def numpy_em_step(covariance_type, init, trans, means, covs, seqs, prior, min_covar):
    """New means (K, D) and covariances (K, D, D) after one EM step (the module docstring of
    cflow_jax.emissions.gaussian); covs are full (K, D, D)."""
    def log_density(x):
        diff = x[:, None, :] - means[None]
        maha = np.einsum("tkd,tkd->tk", diff, np.linalg.solve(covs[None], diff[..., None])[..., 0])
        return -0.5 * (maha + np.linalg.slogdet(covs)[1] + D * np.log(2 * np.pi))

    x = np.concatenate(seqs)
    w = np.concatenate([numpy_posteriors(np.log(init), np.log(trans), log_density(s)) for s in seqs])
    n = w.sum(0)
    new_means = w.T @ x / n[:, None]
    scatter = np.stack([(w[:, k, None] * (x - new_means[k])).T @ (x - new_means[k]) for k in range(K)])
    eye = np.eye(D)
    if covariance_type == "full":
        new = (scatter + prior * eye) / (n + prior)[:, None, None]
    elif covariance_type == "tied":
        new = np.broadcast_to((scatter.sum(0) + prior * eye) / (n.sum() + prior), (K, D, D))
    else:
        var = (np.diagonal(scatter, axis1=1, axis2=2) + prior) / (n + prior)[:, None]
        if covariance_type == "spherical":
            var = np.broadcast_to(var.mean(1, keepdims=True), var.shape)
        new = var[:, :, None] * eye
    return new_means, new + min_covar * eye


@pytest.mark.parametrize("covariance_type", COVARIANCE_TYPES)
def test_one_em_step_equals_a_numpy_reference_and_hmmlearns_prior(covariance_type, x64, rng):
    init, trans, means, covars = random_parameters(rng, covariance_type)
    seqs = [rng.normal(scale=2, size=(n, D)) for n in (6, 9, 4, 7)]
    prior, min_covar = 0.7, 0.01
    model = cj.gaussian_hmm(init, trans, means, covars, covariance_type=covariance_type,
                            covariance_prior=prior, min_covar=min_covar, max_iters=1, tol=0.0)
    fitted = cj.fit(model.config, seqs, key=0, init_model=model)
    full = np.asarray(model.emission.covariances)
    want_means, want_covs = numpy_em_step(covariance_type, init, trans, means, full, seqs, prior, min_covar)
    np.testing.assert_allclose(fitted.emission.means, want_means, rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(fitted.emission.covariances, want_covs, rtol=1e-10, atol=1e-12)
    assert_structure(np.asarray(fitted.emission.covariances), covariance_type)
    # The prior is hmmlearn's with covars_prior c (c I for full and tied) and covars_weight c + 1 (c + D); no floor there.
    per_matrix = covariance_type in ("full", "tied")
    ref = hmmlearn_model(covariance_type, init, trans, means, covars, n_iter=1, init_params="", params="mc", means_weight=0.0,
                         covars_prior=prior * np.eye(D) if per_matrix else prior, covars_weight=prior + (D if per_matrix else 1))
    ref.fit(np.concatenate(seqs), lengths=[len(s) for s in seqs])
    _, no_floor = numpy_em_step(covariance_type, init, trans, means, full, seqs, prior, 0.0)
    np.testing.assert_allclose(ref.means_, want_means, rtol=1e-10)
    # hmmlearn keeps spherical variances tiled to (K, D) after its M-step, which its covars_ cannot expand.
    got = np.asarray(ref._covars_)[:, :, None] * np.eye(D) if covariance_type == "spherical" else ref.covars_
    np.testing.assert_allclose(got, no_floor, rtol=1e-10, atol=1e-12)


@pytest.fixture(scope="module")
def fitted():
    """One small fit of each type on the same ramps (float32)."""
    seqs = ramps(np.random.default_rng(1))
    return seqs, {t: cj.fit(cj.GaussianHMMConfig(num_states=K, max_iters=5, covariance_type=t), seqs, key=0) for t in COVARIANCE_TYPES}


@pytest.mark.parametrize("covariance_type", COVARIANCE_TYPES)
def test_fitted_covariances_have_the_types_structure_in_both_units(covariance_type, fitted):
    seqs, models = fitted
    model = models[covariance_type]
    assert model.config.covariance_type == covariance_type
    assert_structure(np.asarray(model.emission.covariances, np.float64), covariance_type)
    params = cj.emission_parameters(model)
    assert params["covariance_type"] == covariance_type and params["covariances"].shape == (K, D, D)
    scale = np.asarray(model.scale, np.float64)
    # The type holds in standardised units: a spherical state's data-unit variances go as scale**2.
    standardised = params["covariances"] / scale[:, None] / scale[None, :]
    assert_structure(standardised, covariance_type)
    if covariance_type == "spherical":
        assert not np.allclose(np.diagonal(params["covariances"], axis1=1, axis2=2)[0], params["covariances"][0, 0, 0])
    assert np.all(np.isfinite(np.asarray(cj.log_likelihood(model, seqs))))


def test_each_m_step_maximises_the_expected_log_likelihood_within_its_type(x64, rng):
    """Without prior and floor, the M-step of a type maximises Q = sum_nk w_nk log N(x_n; mu_k, C_k)
    over its covariances: nested types order their maxima, and moving a variance lowers Q."""
    x = jnp.asarray(rng.normal(size=(40, D)) * [1.0, 2.0, 0.5])
    w = jnp.asarray(rng.dirichlet(np.ones(K), size=40))

    @functools.partial(jax.jit, static_argnums=0)
    def expected(covariance_type, params):
        return jnp.sum(w * gaussian.gaussian_log_prob(params.means, params.scale_trils, x, covariance_type))

    def q(covariance_type, params):
        return float(expected(covariance_type, params))

    best, params = {}, {}
    for t in COVARIANCE_TYPES:
        cfg = cj.GaussianHMMConfig(num_states=K, covariance_type=t, covariance_prior=0.0, min_covar=0.0)
        params[t] = gaussian.init_params(cfg, None, x, w)
        best[t] = q(t, params[t])
    assert best["full"] > best["diag"] > best["spherical"] and best["full"] > best["tied"]
    for t in COVARIANCE_TYPES:
        for factor in (0.9, 1.1):
            moved = params[t].replace(scale_trils=params[t].scale_trils * factor)
            assert q(t, moved) < best[t]


@pytest.mark.parametrize("covariance_type", COVARIANCE_TYPES)
def test_checkpoints_round_trip_each_type(covariance_type, fitted, tmp_path):
    seqs, models = fitted
    cj.save(models[covariance_type], tmp_path / "m")
    loaded = cj.load(tmp_path / "m")
    assert loaded.config == models[covariance_type].config
    for a, b in zip(jax.tree_util.tree_leaves(loaded), jax.tree_util.tree_leaves(models[covariance_type])):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def test_a_checkpoint_without_a_covariance_type_loads_as_full(fitted, tmp_path):
    seqs, models = fitted
    cj.save(models["full"], tmp_path / "old")
    meta_file = tmp_path / "old" / "cflow_jax.json"
    meta = json.loads(meta_file.read_text())
    del meta["config"]["fields"]["covariance_type"]
    meta_file.write_text(json.dumps(meta))
    loaded = cj.load(tmp_path / "old")
    assert loaded.config.covariance_type == "full"
    np.testing.assert_array_equal(cj.log_likelihood(loaded, seqs), cj.log_likelihood(models["full"], seqs))


def test_tied_sweep_members_equal_their_own_fits(x64, rng):
    """Padded to K_max, the inactive states change nothing: the tied covariance pools the active states only."""
    seqs = ramps(rng, count=6)
    cfg = cj.GaussianHMMConfig(num_states=3, max_iters=6, covariance_type="tied")
    res = cj.sweep(cfg, seqs, num_states=[2, 3], seeds=[0])
    member = res.model(num_states=2, seed=0)  # padded with one inactive state
    alone = cj.fit(cfg.replace(num_states=2), seqs, key=0)
    np.testing.assert_allclose(cj.log_likelihood(member, seqs), cj.log_likelihood(alone, seqs), rtol=1e-9)
    np.testing.assert_allclose(member.emission.covariances, alone.emission.covariances, rtol=1e-9, atol=1e-12)


@pytest.mark.parametrize("covariance_type", ["diag", "spherical", "tied"])
def test_state_traversal_keeps_the_type_and_the_floor(covariance_type, fitted):
    seqs, models = fitted
    source = models[covariance_type]
    target = transfer_target()
    result = transfer.traverse_source_states(source, target, covariance_floor=0.75)
    kinds = {e[3] for e in result.events}
    assert kinds == {"update", "new"}, kinds
    scale = np.asarray(source.scale, np.float64)
    standardised = result.covariances / scale[:, None] / scale[None, :]
    assert_structure(standardised, covariance_type)
    source_covs = cj.emission_parameters(source)["covariances"]
    for k in range(K):  # the floor: every traversed source state stays >= 0.75 x its reference
        ref = np.linalg.cholesky(source_covs[k])
        w = np.linalg.solve(ref, np.linalg.solve(ref, result.covariances[k]).T).T
        assert np.linalg.eigvalsh(0.5 * (w + w.T)).min() >= 0.75 - 1e-6


def test_the_transferred_model_keeps_the_type(fitted):
    """Tied: after the change back to standardised units every state holds the very same covariance."""
    seqs, models = fitted
    target = transfer_target()
    model = cj.state_traversal_transfer(models["tied"], target, key=0, max_iters=2)
    assert model.config.covariance_type == "tied" and model.num_states > K
    assert_structure(np.asarray(model.emission.covariances, np.float64), "tied")
    assert np.all(np.isfinite(np.asarray(cj.log_likelihood(model, target))))


def test_tied_traversal_moves_the_shared_covariance():
    means = np.array([[0.0, 0.0], [5.0, 0.0]])
    shared = np.array([[1.0, 0.3], [0.3, 1.0]])
    result = traverse_states(means, np.stack([shared, shared]), [np.array([[1.0, 1.0]])], 0.5, -np.inf, covariance_type="tied")
    mu = means[0] + 0.5 * (np.array([1.0, 1.0]) - means[0])
    d = (mu - np.array([1.0, 1.0]))[:, None]
    np.testing.assert_allclose(result.covariances, np.stack([shared + 0.5 * (d @ d.T - shared)] * 2))


@pytest.mark.parametrize("covariance_type", ["diag", "spherical", "tied"])
def test_cflowhmm_gaussian_start_equals_each_type(covariance_type, x64, rng):
    gauss = cj.gaussian_hmm(*random_parameters(rng, covariance_type), covariance_type=covariance_type)
    model = flow_start.from_gaussian_hmm(cj.CFlowHMMConfig(num_states=K, num_layers=0), gauss, 0)
    seqs = [rng.normal(scale=2, size=(n, D)) for n in LENGTHS]
    np.testing.assert_allclose(cj.log_likelihood(model, seqs), cj.log_likelihood(gauss, seqs), rtol=1e-9)


def test_bad_covariance_types_and_shapes_say_what_to_pass(rng):
    init, trans, means, _ = random_parameters(rng, "full")
    names = "covariance_type must be one of 'full', 'diag', 'spherical', 'tied'; got 'diagonal'"
    with pytest.raises(ValueError, match=names):
        cj.GaussianHMMConfig(num_states=2, covariance_type="diagonal")
    with pytest.raises(ValueError, match=names):
        cj.gaussian_hmm(init, trans, means, np.ones((K, D)), covariance_type="diagonal")
    with pytest.raises(ValueError, match="covariance_type must be one of"):
        traverse_states(means, np.stack([np.eye(D)] * K), [], 0.5, 0.0, covariance_type="diagonal")
    wrong = {"full": np.ones((K, D)), "diag": np.ones((K, D, D)), "spherical": np.ones((K, D)), "tied": np.ones((K, D, D))}
    want = {"full": r"\(3, 3, 3\), \(K, D, D\)", "diag": r"\(3, 3\), \(K, D\)", "spherical": r"\(3,\), \(K,\)", "tied": r"\(3, 3\), \(D, D\)"}
    for covariance_type, covars in wrong.items():
        with pytest.raises(ValueError, match=f"covariance_type='{covariance_type}' must have shape {want[covariance_type]}"):
            cj.gaussian_hmm(init, trans, means, covars, covariance_type=covariance_type)
    with pytest.raises(ValueError, match="variances and must be > 0"):
        cj.gaussian_hmm(init, trans, means, -np.ones(K), covariance_type="spherical")
    with pytest.raises(ValueError, match="positive-definite"):
        cj.gaussian_hmm(init, trans, means, -np.eye(D), covariance_type="tied")
