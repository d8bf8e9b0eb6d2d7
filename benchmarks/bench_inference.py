"""Inference and EM speed of cflow_jax against dynamax, hmmlearn and (optionally) pomegranate.

    .venv/bin/python benchmarks/bench_inference.py --out results.json [--quick] [--forward-only]

Two problems, the same data for every library (written once to a temporary .npz):

1. Forward log-likelihood of N=1000 sequences, T=200, D=16, K=9, full-covariance
   Gaussian emissions, the emission log-likelihoods computed inside the timed call for
   every library. Rows: ours (``cj.log_likelihood``), a hand-written scaled forward in
   JAX (the floor), dynamax (jit + vmap of ``GaussianHMM.marginal_log_prob``, and of
   ``hmm_filter`` on log-likelihoods from dynamax's own emission distributions),
   distrax (jit + vmap of ``distrax.HMM.forward``),
   hmmlearn (``score`` with ``lengths``) and pomegranate 1.1.2 (PyTorch CPU) when it is
   installed. Run time is the median of repeats after a first call; compilation
   (first call minus run time) is reported apart. Ours, the plain scan and dynamax's
   ``hmm_filter`` are timed once more side by side in one process (rounds of one call
   each, first calls with the compilation cache off): the ratios the targets read.
2. 20 EM iterations (tol=0), N=200, T=100, D=8, K=9: ours (``cj.fit``), dynamax
   ``fit_em`` and hmmlearn ``fit``, the two references started from our initial model.
   Cold = the first fit in a fresh process (compilation included, imports reported
   apart), the median over several fresh processes; warm = median of later fits in the
   same process.

Every measurement runs in its own subprocess. hmmlearn is timed with
OPENBLAS_NUM_THREADS=1 and with the default thread count (OPENBLAS_CORETYPE and
OPENBLAS_L2_SIZE unset together in those subprocesses only) and the faster is quoted;
a setting that takes too long is cut off and reported as such.
"""

from __future__ import annotations

import argparse
import itertools
import json
import os
import shutil
import sys
import tempfile

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import _timing  # noqa: E402

FWD = dict(N=1000, T=200, D=16, K=9)
EM = dict(N=200, T=100, D=8, K=9, iters=20)
OPENBLAS_PINS = _timing.OPENBLAS_PINS


# ----------------------------------------------------------------------------- data


def _random_hmm(rng, k, d):
    import numpy as np

    init = rng.dirichlet(np.ones(k))
    trans = rng.dirichlet(np.ones(k), size=k) + 4 * np.eye(k)
    trans /= trans.sum(1, keepdims=True)
    means = rng.normal(scale=2.0, size=(k, d))
    a = rng.normal(size=(k, d, d)) * 0.3
    covs = a @ np.swapaxes(a, 1, 2) + 0.5 * np.eye(d)
    return init, trans, means, covs


def _sample(rng, init, trans, means, covs, n, t):
    import numpy as np

    k, d = means.shape
    states = np.empty((n, t), int)
    states[:, 0] = rng.choice(k, size=n, p=init)
    cum = np.cumsum(trans, 1)
    for step in range(1, t):
        u = rng.random(n)
        states[:, step] = np.minimum((u[:, None] > cum[states[:, step - 1]]).sum(1), k - 1)
    trils = np.linalg.cholesky(covs)
    eps = rng.normal(size=(n, t, d))
    x = means[states] + np.einsum("ntde,nte->ntd", trils[states], eps)
    return x.astype(np.float32)


def make_data(path_fwd, path_em):
    import numpy as np

    rng = np.random.default_rng(0)
    params = _random_hmm(rng, FWD["K"], FWD["D"])
    x = _sample(rng, *params, FWD["N"], FWD["T"])
    np.savez(path_fwd, init=params[0], trans=params[1], means=params[2], covs=params[3], x=x)
    rng = np.random.default_rng(1)
    params = _random_hmm(rng, EM["K"], EM["D"])
    x = _sample(rng, *params, EM["N"], EM["T"])
    np.savez(path_em, x=x)


# ----------------------------------------------------------------------------- workers


def _jax_setup():
    os.environ.setdefault("JAX_PLATFORMS", "cpu")


def _run_timed(fn, repeats):
    """First call (compile + run) and the run-time summary of `repeats` later calls."""
    first, result = _timing.time_call(fn)
    times = _timing.time_repeats(fn, repeats=repeats, warmup=0)
    s = _timing.summary(times)
    s["first_call_s"] = first
    s["compile_s"] = max(first - s["median_s"], 0.0)
    return s, result


def _timed_row(fn, repeats):
    import numpy as np

    s, ll = _run_timed(fn, repeats)
    s["loglik_sum"] = float(np.sum(np.asarray(ll, np.float64)))
    return s


def _fwd_ours(data):
    """() -> (N,) log-likelihoods: ``cj.log_likelihood`` on a Demos built from the arrays."""
    import jax
    import numpy as np

    import cflow_jax as cj

    d = np.load(data)
    model = cj.gaussian_hmm(d["init"], d["trans"], d["means"], d["covs"])
    x = d["x"]
    demos = cj.Demos(x=jax.numpy.asarray(x), lengths=jax.numpy.full((x.shape[0],), x.shape[1], jax.numpy.int32))
    return lambda: jax.block_until_ready(cj.log_likelihood(model, demos))


def worker_fwd_ours(data, repeats):
    _jax_setup()
    return _timed_row(_fwd_ours(data), repeats)


def worker_fwd_plain(data, repeats):
    _jax_setup()
    return _timed_row(_fwd_plain(data), repeats)


def worker_fwd_same_process(data, repeats):
    """Ours, the plain scan and dynamax's hmm_filter in one process: each one's first call
    (compilation included) in turn, then ``repeats`` rounds that call each once, in every
    order in turn (no row runs more often right after the slow dynamax row than another).
    First calls compile: the persistent compilation cache is off."""
    _jax_setup()
    os.environ["CFLOW_JAX_CACHE_DIR"] = "off"
    import jax
    import numpy as np

    jax.block_until_ready(jax.jit(lambda a: a + 1)(np.zeros(2)))  # backend start-up outside every row
    rows = {"ours": _fwd_ours(data), "plain_jax": _fwd_plain(data), "dynamax_hmm_filter": _fwd_dynamax(data)["hmm_filter"]}
    out = {}
    for name, fn in rows.items():
        first, ll = _timing.time_call(fn)
        out[name] = {"first_call_s": first, "loglik_sum": float(np.sum(np.asarray(ll, np.float64))), "times": []}
    orders = list(itertools.permutations(rows))  # over 6 rounds every row follows every other as often
    for i in range(repeats):
        for name in orders[i % len(orders)]:
            out[name]["times"].append(_timing.time_call(rows[name])[0])
    for name, row in out.items():
        row.update(_timing.summary(row.pop("times")))
        row["compile_s"] = max(row["first_call_s"] - row["median_s"], 0.0)
    return out


def plain_emission(means, covs, x):
    """The plain program's emission term: Mahalanobis terms through the precision Cholesky
    factors, one matmul per state. (K, D), (K, D, D), (N, T, D) -> (N, T, K)."""
    import math

    import jax
    import jax.numpy as jnp

    dim = x.shape[-1]
    trils = jnp.linalg.cholesky(covs)
    inv = jax.vmap(lambda l: jax.scipy.linalg.solve_triangular(l, jnp.eye(dim), lower=True))(trils)
    pts = x.reshape(-1, dim)
    maha = jax.lax.map(lambda a: jnp.sum(jnp.square((pts - a[0]) @ a[1].T), -1), (means, inv)).T
    half_log_det = jnp.sum(jnp.log(jnp.diagonal(trils, axis1=1, axis2=2)), -1)
    return (-0.5 * maha - half_log_det - 0.5 * dim * math.log(2 * math.pi)).reshape(*x.shape[:-1], -1)


def plain_scan(init, trans, ll):
    """The plain program's forward pass: the textbook scaled recursion over a per-sequence
    scan, vmapped over sequences. (K,), (K, K), (N, T, K) -> (N,)."""
    import jax
    import jax.numpy as jnp

    def one(ll):
        m = ll.max(-1, keepdims=True)
        e = jnp.exp(ll - m)

        def step(alpha, e_t):
            a = (alpha @ trans) * e_t
            s = a.sum()
            return a / s, jnp.log(s)

        a0 = init * e[0]
        _, logs = jax.lax.scan(step, a0 / a0.sum(), e[1:])
        return jnp.log(a0.sum()) + logs.sum() + m.sum()

    return jax.vmap(one)(ll)


def _fwd_plain(data):
    """A hand-written scaled forward in JAX (``plain_emission`` then ``plain_scan``, one
    program). No padding, no masks, no fallbacks."""
    import jax
    import jax.numpy as jnp
    import numpy as np

    d = np.load(data)
    init, trans, means, covs = (jnp.asarray(d[k], jnp.float32) for k in ("init", "trans", "means", "covs"))
    x = jnp.asarray(d["x"])
    loglik = jax.jit(lambda init, trans, means, covs, x: plain_scan(init, trans, plain_emission(means, covs, x)))
    return lambda: jax.block_until_ready(loglik(init, trans, means, covs, x))


def _dynamax_model(k, dim, init, trans, means, covs):
    import jax.numpy as jnp
    from dynamax.hidden_markov_model import GaussianHMM

    hmm = GaussianHMM(k, dim)
    params, props = hmm.initialize(
        initial_probs=jnp.asarray(init, jnp.float32),
        transition_matrix=jnp.asarray(trans, jnp.float32),
        emission_means=jnp.asarray(means, jnp.float32),
        emission_covariances=jnp.asarray(covs, jnp.float32),
    )
    return hmm, params, props


def worker_fwd_dynamax(data, repeats):
    _jax_setup()
    return {name: _timed_row(fn, repeats) for name, fn in _fwd_dynamax(data).items()}


def _fwd_dynamax(data):
    """{"marginal_log_prob": fn, "hmm_filter": fn}, each () -> (N,) log-likelihoods."""
    import jax
    import jax.numpy as jnp
    import numpy as np
    from dynamax.hidden_markov_model.inference import hmm_filter

    d = np.load(data)
    x = jnp.asarray(d["x"])
    k, dim = d["means"].shape
    hmm, params, _ = _dynamax_model(k, dim, d["init"], d["trans"], d["means"], d["covs"])

    marginal = jax.jit(jax.vmap(lambda p, xs: hmm.marginal_log_prob(p, xs), in_axes=(None, 0)))

    @jax.jit
    def filtered(p, xs):
        # dynamax's own emission distributions, evaluated on all points at once.
        pts = xs.reshape(-1, dim)
        logl = jax.vmap(lambda s: hmm.emission_component.distribution(p.emissions, s).log_prob(pts))(jnp.arange(k)).T
        logl = logl.reshape(xs.shape[0], xs.shape[1], k)
        post = jax.vmap(hmm_filter, in_axes=(None, None, 0))(p.initial.probs, p.transitions.transition_matrix, logl)
        return post.marginal_loglik

    return {name: (lambda fn=fn: jax.block_until_ready(fn(params, x))) for name, fn in (("marginal_log_prob", marginal), ("hmm_filter", filtered))}


def worker_fwd_distrax(data, repeats):
    """distrax.HMM.forward (jit + vmap over sequences), full-covariance Gaussian observations
    (distrax.MultivariateNormalTri on the covariances' Cholesky factors)."""
    _jax_setup()
    import jax
    import jax.numpy as jnp
    import numpy as np

    from cflow_jax.emissions._distrax import distrax as load_distrax

    distrax = load_distrax()
    d = np.load(data)
    scale_tri = np.linalg.cholesky(d["covs"])

    @jax.jit
    def loglik(init, trans, means, tri, xs):
        hmm = distrax.HMM(distrax.Categorical(probs=init), distrax.Categorical(probs=trans), distrax.MultivariateNormalTri(means, tri))
        return jax.vmap(lambda x: hmm.forward(x)[0])(xs)

    args = [jnp.asarray(a, jnp.float32) for a in (d["init"], d["trans"], d["means"], scale_tri, d["x"])]
    s, ll = _run_timed(lambda: jax.block_until_ready(loglik(*args)), repeats)
    s["loglik_sum"] = float(np.sum(np.asarray(ll, np.float64)))
    return s


def _threads_info():
    try:
        from threadpoolctl import threadpool_info

        return [(i.get("internal_api"), i.get("num_threads"), i.get("architecture")) for i in threadpool_info()]
    except Exception as e:  # pragma: no cover - informational only
        return str(e)


def worker_fwd_hmmlearn(data, repeats):
    import numpy as np
    from hmmlearn.hmm import GaussianHMM

    d = np.load(data)
    x = d["x"].astype(np.float64)
    n, t, dim = x.shape
    m = GaussianHMM(n_components=d["init"].shape[0], covariance_type="full")
    m.startprob_, m.transmat_, m.means_, m.covars_ = d["init"], d["trans"], d["means"], d["covs"]
    flat, lengths = x.reshape(-1, dim), np.full(n, t)
    s, total = _run_timed(lambda: m.score(flat, lengths=lengths), repeats)
    s["compile_s"] = None
    s["loglik_sum"] = float(total)
    s["threads"] = _threads_info()
    return s


def worker_fwd_pomegranate(data, repeats):
    import numpy as np

    try:
        import torch
        from pomegranate.distributions import Normal
        from pomegranate.hmm import DenseHMM
    except Exception as e:
        return {"skipped": f"pomegranate/torch not importable: {e}"}
    d = np.load(data)
    k = d["init"].shape[0]
    dists = [Normal(means=d["means"][i].astype(np.float32), covs=d["covs"][i].astype(np.float32), covariance_type="full") for i in range(k)]
    model = DenseHMM(dists, edges=d["trans"].astype(np.float32), starts=d["init"].astype(np.float32), ends=np.ones(k, np.float32))
    x = torch.from_numpy(d["x"])

    def run():
        with torch.no_grad():
            return model.log_probability(x)

    s, ll = _run_timed(run, repeats)
    s["compile_s"] = None
    s["loglik_sum"] = float(ll.double().sum())
    s["torch"] = f"{torch.__version__}, {torch.get_num_threads()} threads"
    return s


def _em_config():
    import cflow_jax as cj

    return cj.GaussianHMMConfig(num_states=EM["K"], max_iters=EM["iters"], tol=0.0)


def worker_em_init(data, out_path):
    """Our starting model in the data's units, for the references to start from."""
    _jax_setup()
    import jax
    import numpy as np

    import cflow_jax as cj
    from cflow_jax import em

    x = np.load(data)["x"]
    demos = cj.Demos(x=jax.numpy.asarray(x), lengths=jax.numpy.full((x.shape[0],), x.shape[1], jax.numpy.int32))
    k_init, _ = jax.random.split(jax.random.PRNGKey(0))
    shift, scale = em.fit_standardizer(demos)
    z = em._standardized(demos.x, shift, scale, demos.mask)
    m0 = em.initial_model(_em_config(), k_init, z, demos.lengths, shift, scale)
    scale, shift = np.asarray(scale, np.float64), np.asarray(shift, np.float64)
    np.savez(
        out_path,
        init=np.exp(np.asarray(m0.log_initial, np.float64)),
        trans=np.exp(np.asarray(m0.log_transition, np.float64)),
        means=np.asarray(m0.emission.means, np.float64) * scale + shift,
        covs=np.asarray(m0.emission.covariances, np.float64) * scale[:, None] * scale[None, :],
    )
    return {"ok": True}


def worker_em_ours(data, repeats, variant="fit"):
    t_import, _ = _timing.time_call(lambda: (_jax_setup(), __import__("jax"), __import__("cflow_jax")))
    import jax
    import jax.numpy as jnp
    import numpy as np

    import cflow_jax as cj
    from cflow_jax import em

    x = np.load(data)["x"]
    demos = cj.Demos(x=jnp.asarray(x), lengths=jnp.full((x.shape[0],), x.shape[1], jnp.int32))
    cfg = _em_config()

    if variant == "fit":
        fit = lambda: jax.block_until_ready(cj.fit(cfg, demos, key=jax.random.PRNGKey(0)))
    else:
        # cj.fit with em.initial_model compiled as one program (the em/loop.py change proposed
        # in the report); otherwise the same steps as em.fit.
        init_jit = jax.jit(em.initial_model, static_argnums=0)

        def fit():
            k_init, k_em = jax.random.split(jax.random.PRNGKey(0))
            shift, scale = em.fit_standardizer(demos)
            z = em._standardized(demos.x, shift, scale, demos.mask)
            model = init_jit(cfg, k_init, z, demos.lengths, shift, scale)
            return jax.block_until_ready(em._run_em_jit(model, z, demos.lengths, k_em, freeze=(), progress=False))

    cold, model = _timing.time_call(fit)
    warm = _timing.summary(_timing.time_repeats(fit, repeats=repeats, warmup=0)) if repeats else {}
    ll = float(np.mean(np.asarray(cj.log_likelihood(model, demos), np.float64)))
    return {"import_s": t_import, "cold_s": cold, "warm": warm, "iterations": int(model.info.iterations), "final_mean_loglik": ll}


def worker_em_dynamax(data, init_path, repeats):
    t_import, _ = _timing.time_call(lambda: (_jax_setup(), __import__("jax"), __import__("dynamax.hidden_markov_model")))
    import jax
    import jax.numpy as jnp
    import numpy as np

    x = jnp.asarray(np.load(data)["x"])
    p0 = np.load(init_path)
    k, dim = p0["means"].shape
    hmm, params, props = _dynamax_model(k, dim, p0["init"], p0["trans"], p0["means"], p0["covs"])

    def fit():
        return jax.block_until_ready(hmm.fit_em(params, props, x, num_iters=EM["iters"], verbose=False))

    cold, (fitted, lps) = _timing.time_call(fit)
    warm = _timing.summary(_timing.time_repeats(fit, repeats=repeats, warmup=0)) if repeats else {}
    ll = float(np.mean(np.asarray(jax.vmap(lambda xs: hmm.marginal_log_prob(fitted, xs))(x), np.float64)))
    return {"import_s": t_import, "cold_s": cold, "warm": warm, "iterations": int(lps.shape[0]), "final_mean_loglik": ll}


def worker_em_hmmlearn(data, init_path, repeats):
    t_import, _ = _timing.time_call(lambda: __import__("hmmlearn.hmm"))
    import numpy as np
    from hmmlearn.hmm import GaussianHMM

    x = np.load(data)["x"].astype(np.float64)
    n, t, dim = x.shape
    p0 = np.load(init_path)
    flat, lengths = x.reshape(-1, dim), np.full(n, t)

    def fit():
        m = GaussianHMM(n_components=p0["init"].shape[0], covariance_type="full", n_iter=EM["iters"], tol=-np.inf, init_params="", params="stmc")
        m.startprob_, m.transmat_, m.means_, m.covars_ = p0["init"], p0["trans"], p0["means"], p0["covs"]
        return m.fit(flat, lengths=lengths)

    cold, m = _timing.time_call(fit)
    warm = _timing.summary(_timing.time_repeats(fit, repeats=repeats, warmup=0)) if repeats else {}
    return {
        "import_s": t_import,
        "cold_s": cold,
        "warm": warm,
        "iterations": int(m.monitor_.iter),
        "final_mean_loglik": float(m.score(flat, lengths=lengths) / n),
        "threads": _threads_info(),
    }


WORKERS = {
    "fwd_ours": worker_fwd_ours,
    "fwd_plain": worker_fwd_plain,
    "fwd_same_process": worker_fwd_same_process,
    "fwd_dynamax": worker_fwd_dynamax,
    "fwd_distrax": worker_fwd_distrax,
    "fwd_hmmlearn": worker_fwd_hmmlearn,
    "fwd_pomegranate": worker_fwd_pomegranate,
}


# ----------------------------------------------------------------------------- driver


def _spawn(args, timeout, env=None, unset=()):
    return _timing.spawn_self(__file__, args, timeout, env=env, unset=unset)


def _hmmlearn_settings():
    """(label, env, unset) for the two thread settings."""
    return _timing.HMMLEARN_THREAD_SETTINGS


def _best(entries, key):
    ok = {name: e for name, e in entries.items() if isinstance(e, dict) and e.get(key) is not None and "error" not in e}
    if not ok:
        return None, None
    name = min(ok, key=lambda n: ok[n][key])
    return name, ok[name]


def _median(values):
    values = [v for v in values if v is not None]
    return _timing.summary(values)["median_s"] if values else None


def run_benchmark(args):
    results = {"machine_before": _timing.machine_info(), "forward": {"problem": FWD}, "em": {"problem": EM}}
    reps = 3 if args.quick else args.repeats
    cold_reps = 1 if args.quick else args.cold_repeats
    tmp = tempfile.mkdtemp(prefix="bench_inference_")
    fwd_data, em_data, em_init = (os.path.join(tmp, f) for f in ("fwd.npz", "em.npz", "em_init.npz"))
    make_data(fwd_data, em_data)

    # 1. forward log-likelihood
    fwd = results["forward"]
    fwd["ours"] = _spawn(["fwd_ours", fwd_data, reps], args.timeout)
    fwd["plain_jax"] = _spawn(["fwd_plain", fwd_data, reps], args.timeout)
    dyn = _spawn(["fwd_dynamax", fwd_data, reps], args.timeout)
    if "error" in dyn:
        fwd["dynamax_marginal_log_prob"] = fwd["dynamax_hmm_filter"] = dyn
    else:
        fwd["dynamax_marginal_log_prob"], fwd["dynamax_hmm_filter"] = dyn["marginal_log_prob"], dyn["hmm_filter"]
    fwd["distrax_hmm_forward"] = _spawn(["fwd_distrax", fwd_data, reps], args.timeout)
    results["forward_same_process"] = _spawn(["fwd_same_process", fwd_data, reps], args.timeout)
    for label, env, unset in _hmmlearn_settings():
        fwd[f"hmmlearn [{label}]"] = _spawn(["fwd_hmmlearn", fwd_data, reps], args.hmmlearn_timeout, env, unset)
    pom = _spawn(["fwd_pomegranate", fwd_data, reps], args.timeout)
    if "skipped" not in pom:
        fwd["pomegranate"] = pom
    else:
        results["pomegranate_skipped"] = pom["skipped"]

    # 2. EM
    em = results["em"]
    if args.forward_only:
        results["machine_after"] = _timing.machine_info()
        shutil.rmtree(tmp, ignore_errors=True)
        return results
    init = _spawn(["em_init", em_data, em_init], args.timeout)
    if "error" in init:
        raise SystemExit(f"could not build the EM starting model: {init['error']}")
    em["ours"] = [_spawn(["em_ours", em_data, reps if i == 0 else 0, "fit"], args.timeout) for i in range(cold_reps)]
    if not args.skip_variant:
        em["ours_jit_initial_model"] = [_spawn(["em_ours", em_data, reps if i == 0 else 0, "jit_init"], args.timeout) for i in range(cold_reps)]
    em["dynamax_fit_em"] = [_spawn(["em_dynamax", em_data, em_init, reps if i == 0 else 0], args.timeout) for i in range(cold_reps)]
    for label, env, unset in _hmmlearn_settings():
        runs, n = [], cold_reps
        for i in range(n):
            r = _spawn(["em_hmmlearn", em_data, em_init, min(reps, 2) if i == 0 else 0], args.hmmlearn_timeout, env, unset)
            runs.append(r)
            if "error" in r:
                break  # a setting that already timed out is not run again
        em[f"hmmlearn [{label}]"] = runs
    results["machine_after"] = _timing.machine_info()
    shutil.rmtree(tmp, ignore_errors=True)
    return results


def _em_row(runs):
    """Median cold and warm over the fresh processes of one EM row."""
    ok = [r for r in runs if "error" not in r]
    if not ok:
        return {"error": runs[0].get("error") if runs else "not run"}
    warm = ok[0].get("warm") or {}
    return {
        "cold_s": _median([r["cold_s"] for r in ok]),
        "cold_runs_s": [r["cold_s"] for r in ok],
        "import_s": _median([r["import_s"] for r in ok]),
        "warm_s": warm.get("median_s"),
        "iterations": ok[0]["iterations"],
        "final_mean_loglik": ok[0]["final_mean_loglik"],
    }


def summarize(results):
    fwd, em = results["forward"], results["em"]
    lines, summary = [], {}

    # forward table
    ours = fwd["ours"]
    hl_name, hl = _best({k: v for k, v in fwd.items() if k.startswith("hmmlearn")}, "median_s")
    dyn_name, dyn = _best({k: v for k, v in fwd.items() if k.startswith("dynamax")}, "median_s")
    ref_ll = hl["loglik_sum"] if hl else ours.get("loglik_sum")
    lines.append(f"Forward log-likelihood, N={FWD['N']} T={FWD['T']} D={FWD['D']} K={FWD['K']} (emission log-likelihoods included)")
    lines.append(f"{'row':44s} {'median ms':>10s} {'compile s':>10s} {'vs ours':>8s} {'rel. diff of sum':>17s}")
    for name, e in fwd.items():
        if name == "problem":
            continue
        if "error" in e:
            lines.append(f"{name:44s} {e['error'][:70]}")
            continue
        ratio = e["median_s"] / ours["median_s"]
        comp = "" if e.get("compile_s") is None else f"{e['compile_s']:.2f}"
        rel = abs(e["loglik_sum"] - ref_ll) / abs(ref_ll)
        lines.append(f"{name:44s} {e['median_s'] * 1e3:10.1f} {comp:>10s} {ratio:7.2f}x {rel:17.1e}")
    fs = {
        "ours_ms": ours["median_s"] * 1e3,
        "ours_over_plain_jax": ours["median_s"] / fwd["plain_jax"]["median_s"] if "error" not in fwd["plain_jax"] else None,
        "dynamax_best": dyn_name,
        "dynamax_over_ours": dyn["median_s"] / ours["median_s"] if dyn else None,
        "hmmlearn_best": hl_name,
        "hmmlearn_over_ours": hl["median_s"] / ours["median_s"] if hl else None,
    }
    if "pomegranate" in fwd and "error" not in fwd["pomegranate"]:
        fs["pomegranate_over_ours"] = fwd["pomegranate"]["median_s"] / ours["median_s"]
    same = {k: v for k, v in results.get("forward_same_process", {}).items() if isinstance(v, dict)}  # rows, not process_s
    if "ours" in same:
        o = same["ours"]
        fs["same_process"] = {
            "ours_ms": o["median_s"] * 1e3,
            "ours_first_call_s": o["first_call_s"],
            **{f"ours_over_{k}": o["median_s"] / v["median_s"] for k, v in same.items() if k != "ours"},
            **{f"{k}_over_ours": v["median_s"] / o["median_s"] for k, v in same.items() if k != "ours"},
            "first_call_s": {k: v["first_call_s"] for k, v in same.items()},
        }
        lines.append("")
        lines.append("The same forward rows in one process (first call each, then rounds of one call each):")
        lines.append(f"{'row':44s} {'median ms':>10s} {'first call s':>13s} {'vs ours':>8s}")
        for name, e in same.items():
            lines.append(f"{name:44s} {e['median_s'] * 1e3:10.1f} {e['first_call_s']:13.2f} {e['median_s'] / o['median_s']:7.2f}x")
    sp = fs.get("same_process", {})
    fs["targets"] = {
        ">= 8x faster than dynamax (same process)": sp.get("dynamax_hmm_filter_over_ours", 0) >= 8,
        "<= 1.1x the plain scaled JAX scan (same process)": sp.get("ours_over_plain_jax", 99) <= 1.1,
        ">= 6x faster than hmmlearn": (fs["hmmlearn_over_ours"] or 0) >= 6,
    }
    if "pomegranate_over_ours" in fs:
        fs["targets"][">= 1.7x faster than pomegranate"] = fs["pomegranate_over_ours"] >= 1.7
    summary["forward"] = fs

    # EM table
    rows = {name: _em_row(runs) for name, runs in em.items() if name != "problem"}
    if "ours" not in rows:  # --forward-only
        lines.append("ratios: " + json.dumps({k: v for k, v in fs.items() if k != "targets"}, default=str))
        lines += [f"  [{'met' if v else 'MISSED'}] {k}" for k, v in fs["targets"].items()]
        lines.append(f"load average before {results['machine_before'].get('load_average_1_5_15')}, after {results['machine_after'].get('load_average_1_5_15')}")
        return "\n".join(lines), summary
    summary["em_rows"] = rows
    lines.append("")
    lines.append(f"EM, {EM['iters']} iterations (tol=0), N={EM['N']} T={EM['T']} D={EM['D']} K={EM['K']}; cold = first fit in a fresh process (imports apart)")
    lines.append(f"{'row':44s} {'cold s':>8s} {'warm s':>8s} {'import s':>9s} {'iters':>6s} {'mean loglik':>12s}")
    for name, r in rows.items():
        if "error" in r:
            lines.append(f"{name:44s} {r['error'][:70]}")
            continue
        warm = "" if r["warm_s"] is None else f"{r['warm_s']:.3f}"
        lines.append(f"{name:44s} {r['cold_s']:8.3f} {warm:>8s} {r['import_s']:9.2f} {r['iterations']:6d} {r['final_mean_loglik']:12.2f}")
    hl_rows = {k: v for k, v in rows.items() if k.startswith("hmmlearn") and "error" not in v}
    hl_warm_name, hl_warm = _best(hl_rows, "warm_s")
    hl_cold_name, hl_cold = _best(hl_rows, "cold_s")
    o = rows["ours"]
    es = {"hmmlearn_best_warm": hl_warm_name, "hmmlearn_best_cold": hl_cold_name}
    if "error" not in o:
        es["hmmlearn_warm_over_ours"] = hl_warm["warm_s"] / o["warm_s"] if hl_warm else None
        es["hmmlearn_cold_over_ours"] = hl_cold["cold_s"] / o["cold_s"] if hl_cold else None
        d = rows.get("dynamax_fit_em", {})
        if "error" not in d and d:
            es["dynamax_warm_over_ours"] = d["warm_s"] / o["warm_s"]
            es["dynamax_cold_over_ours"] = d["cold_s"] / o["cold_s"]
        es["targets"] = {
            "warm >= 10x faster than hmmlearn": (es["hmmlearn_warm_over_ours"] or 0) >= 10,
            "cold >= 2x faster than hmmlearn": (es["hmmlearn_cold_over_ours"] or 0) >= 2,
        }
        v = rows.get("ours_jit_initial_model")
        if v and "error" not in v and hl_cold:
            es["hmmlearn_cold_over_ours_jit_initial_model"] = hl_cold["cold_s"] / v["cold_s"]
    summary["em"] = es
    lines.append("")
    lines.append("ratios: " + json.dumps({k: v for k, v in fs.items() if k != "targets"}, default=str))
    lines.append("        " + json.dumps({k: v for k, v in es.items() if k != "targets"}, default=str))
    for k, v in {**fs["targets"], **es.get("targets", {})}.items():
        lines.append(f"  [{'met' if v else 'MISSED'}] {k}")
    lb, la = results["machine_before"].get("load_average_1_5_15"), results["machine_after"].get("load_average_1_5_15")
    lines.append(f"load average before {lb}, after {la} (other processes on this machine distort every row alike)")
    return "\n".join(lines), summary


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", help="write the results as JSON here")
    p.add_argument("--repeats", type=int, default=7, help="timed repeats per row (after the first call)")
    p.add_argument("--cold-repeats", type=int, default=3, help="fresh processes per EM row")
    p.add_argument("--timeout", type=float, default=600.0, help="seconds per subprocess")
    p.add_argument("--hmmlearn-timeout", type=float, default=180.0, help="seconds per hmmlearn subprocess (a thread setting can be very slow)")
    p.add_argument("--skip-variant", action="store_true", help="skip the row with em.initial_model under jit")
    p.add_argument("--quick", action="store_true", help="3 repeats, 1 cold process per row")
    p.add_argument("--forward-only", action="store_true", help="the forward rows only (no EM)")
    p.add_argument("--worker", nargs=argparse.REMAINDER, help=argparse.SUPPRESS)
    args = p.parse_args(argv)

    if args.worker:
        name, rest = args.worker[0], args.worker[1:]
        if name in WORKERS:
            _timing.emit(WORKERS[name](rest[0], int(rest[1])))
        elif name == "em_init":
            _timing.emit(worker_em_init(rest[0], rest[1]))
        elif name == "em_ours":
            _timing.emit(worker_em_ours(rest[0], int(rest[1]), rest[2]))
        elif name == "em_dynamax":
            _timing.emit(worker_em_dynamax(rest[0], rest[1], int(rest[2])))
        elif name == "em_hmmlearn":
            _timing.emit(worker_em_hmmlearn(rest[0], rest[1], int(rest[2])))
        else:
            raise SystemExit(f"unknown worker {name}")
        return

    results = run_benchmark(args)
    table, summary = summarize(results)
    results["summary"] = summary
    results["table"] = table
    print(table)
    if args.out:
        _timing.write_json(args.out, results)
        print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
