"""Hidden-state sweep speed: ``cj.sweep`` (one compiled, vmapped program) against hmmlearn and dynamax.

1. Gaussian sweep: 35 full-covariance Gaussian HMMs (K = 3..9 x 5 seeds) on 30 sequences,
   T = 8, D = 8, exactly 50 EM iterations each (tol = 0 / -inf):
   - ours: ``cj.sweep(GaussianHMMConfig(max_iters=50, tol=0), ...)``; cold = a fresh process,
     compilation included; warm = later calls in that process;
   - hmmlearn: a Python loop over the 35 models (``GaussianHMM(..., n_iter=50, tol=-inf)``),
     with OPENBLAS_NUM_THREADS=1 and with the default thread count (each in its own
     subprocess; the faster is quoted);
   - dynamax: ``jit(vmap(initialize(kmeans) + fit_em))`` over the seeds, one compilation per K.
2. C-FlowHMM sweep, K = 3..9 x 5 seeds, on one LASA shape's training split (default
   CFlowHMMConfig), against fitting the 35 models one by one with ``cj.fit`` (skipped when
   ``CFlowHMMConfig`` does not exist).
3. Scaling of the Gaussian sweep: members 35 -> 70 -> 140 (more seeds) and sequences
   30 -> 300 -> 3000 (cold and warm).

Every measurement runs in its own subprocess. The machine may be shared: the load average
is recorded, and ratios (all rows from one invocation on the same data) are more
trustworthy than absolute times.

    .venv/bin/python benchmarks/bench_sweep.py --out sweep_results.json
    .venv/bin/python benchmarks/bench_sweep.py --quick            # one cold run per row
    .venv/bin/python benchmarks/bench_sweep.py --only gaussian    # gaussian | flow | scaling
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import tempfile
import time

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import _timing  # noqa: E402

GAUSS = dict(R=30, T=8, D=8, K=list(range(3, 10)), seeds=5, iters=50)
OPENBLAS_PINS = _timing.OPENBLAS_PINS


# ----------------------------------------------------------------------------- data


def make_gaussian_data(path, num_sequences=GAUSS["R"], seed=0):
    """Sequences from a 5-state left-to-right Gaussian HMM, (R, T, D) float32."""
    import numpy as np

    rng = np.random.default_rng(seed)
    k, t, d = 5, GAUSS["T"], GAUSS["D"]
    means = rng.normal(scale=2.0, size=(k, d))
    a = rng.normal(size=(k, d, d)) * 0.3
    trils = np.linalg.cholesky(a @ np.swapaxes(a, 1, 2) + 0.5 * np.eye(d))
    states = np.zeros((num_sequences, t), int)
    for step in range(1, t):
        move = rng.random(num_sequences) < 0.5
        states[:, step] = np.minimum(states[:, step - 1] + move, k - 1)
    x = means[states] + np.einsum("ntde,nte->ntd", trils[states], rng.normal(size=(num_sequences, t, d)))
    np.savez(path, x=x.astype(np.float32))


# ----------------------------------------------------------------------------- workers


def _jax_setup():
    os.environ.setdefault("JAX_PLATFORMS", "cpu")


def worker_ours_gauss(data, num_seeds, repeats):
    t_import, _ = _timing.time_call(lambda: (_jax_setup(), __import__("cflow_jax")))
    import jax
    import numpy as np

    import cflow_jax as cj

    x = np.load(data)["x"]
    demos = cj.Demos.from_sequences(list(x))
    cfg = cj.GaussianHMMConfig(num_states=3, max_iters=GAUSS["iters"], tol=0.0)

    def run():
        res = cj.sweep(cfg, demos, num_states=GAUSS["K"], seeds=range(int(num_seeds)))
        return jax.block_until_ready(res)

    cold, res = _timing.time_call(run)
    warm = _timing.summary(_timing.time_repeats(run, repeats=int(repeats), warmup=0)) if int(repeats) else {}
    iters = np.asarray(res.iterations)
    return {
        "import_s": t_import,
        "cold_s": cold,
        "warm": warm,
        "members": int(iters.size),
        "iterations": sorted(set(iters.ravel().tolist())),
        "mean_train_loglik": float(np.mean(np.asarray(res.train_log_likelihood))),
    }


def worker_hmmlearn_gauss(data, num_seeds):
    t_import, _ = _timing.time_call(lambda: __import__("hmmlearn.hmm"))
    import warnings

    import numpy as np
    from hmmlearn.hmm import GaussianHMM

    x = np.load(data)["x"].astype(np.float64)
    n, t, dim = x.shape
    flat, lengths = x.reshape(-1, dim), np.full(n, t)
    iterations, scores, failures = set(), [], 0

    def loop():
        nonlocal failures
        for k in GAUSS["K"]:
            for seed in range(int(num_seeds)):
                m = GaussianHMM(n_components=k, covariance_type="full", n_iter=GAUSS["iters"], tol=-np.inf, random_state=seed)
                with warnings.catch_warnings():
                    warnings.simplefilter("ignore")
                    try:
                        m.fit(flat, lengths=lengths)
                    except (ValueError, np.linalg.LinAlgError):
                        failures += 1
                        continue
                iterations.add(int(m.monitor_.iter))
                scores.append(m.monitor_.history[-1] / n)

    seconds, _ = _timing.time_call(loop)
    return {
        "import_s": t_import,
        "cold_s": seconds,
        "iterations": sorted(iterations),
        "failures": failures,
        "mean_train_loglik": float(np.mean(scores)) if scores else None,
        "threads": os.environ.get("OPENBLAS_NUM_THREADS", "default"),
    }


def worker_dynamax_gauss(data, num_seeds, repeats):
    t_import, _ = _timing.time_call(lambda: (_jax_setup(), __import__("jax"), __import__("dynamax.hidden_markov_model")))
    import jax
    import jax.numpy as jnp
    import numpy as np
    from dynamax.hidden_markov_model import GaussianHMM

    x = jnp.asarray(np.load(data)["x"])
    flat = x.reshape(-1, x.shape[-1])
    keys = jnp.stack([jax.random.PRNGKey(s) for s in range(int(num_seeds))])
    programs = {}

    def fit_all():
        out = []
        for k in GAUSS["K"]:
            if k not in programs:
                hmm = GaussianHMM(k, x.shape[-1])

                def one(key, hmm=hmm):
                    params, props = hmm.initialize(key, method="kmeans", emissions=flat)
                    params, lps = hmm.fit_em(params, props, x, num_iters=GAUSS["iters"], verbose=False)
                    return lps

                programs[k] = jax.jit(jax.vmap(one))
            out.append(jax.block_until_ready(programs[k](keys)))
        return out

    cold, lps = _timing.time_call(fit_all)
    warm = _timing.summary(_timing.time_repeats(fit_all, repeats=int(repeats), warmup=0)) if int(repeats) else {}
    return {"import_s": t_import, "cold_s": cold, "warm": warm, "iterations": int(lps[0].shape[-1]), "compilations": len(programs)}


def _lasa_train():
    import jax

    import cflow_jax as cj

    data = cj.datasets.lasa_keyframes("GShape", jax.random.PRNGKey(0))
    train, _ = cj.datasets.train_test_split(data, jax.random.PRNGKey(1))
    return train.success


def worker_ours_flow(mode):
    t_import, _ = _timing.time_call(lambda: (_jax_setup(), __import__("cflow_jax")))
    import jax
    import numpy as np

    import cflow_jax as cj

    demos = _lasa_train()
    cfg = cj.CFlowHMMConfig(num_states=3)
    ks, seeds = GAUSS["K"], range(GAUSS["seeds"])
    if mode == "sweep":
        seconds, res = _timing.time_call(lambda: jax.block_until_ready(cj.sweep(cfg, demos, num_states=ks, seeds=seeds)))
        iters = np.asarray(res.iterations)
        lls = np.asarray(res.train_log_likelihood)
    else:
        models = {}

        def loop():
            for k in ks:
                for s in seeds:
                    models[k, s] = jax.block_until_ready(cj.fit(cfg.replace(num_states=k), demos, key=jax.random.PRNGKey(s)))

        seconds, _ = _timing.time_call(loop)
        iters = np.array([int(m.info.iterations) for m in models.values()])
        lls = np.array([float(np.mean(np.asarray(cj.log_likelihood(m, demos)))) for m in models.values()])
    return {
        "import_s": t_import,
        "cold_s": seconds,
        "sequences": len(demos),
        "members": int(iters.size),
        "iterations_min_median_max": [int(iters.min()), float(np.median(iters)), int(iters.max())],
        "mean_train_loglik": float(np.mean(lls)),
    }


WORKERS = {
    "ours_gauss": worker_ours_gauss,
    "hmmlearn_gauss": worker_hmmlearn_gauss,
    "dynamax_gauss": worker_dynamax_gauss,
    "ours_flow": worker_ours_flow,
}


# ----------------------------------------------------------------------------- driver


def _spawn(args, timeout, env=None, unset=()):
    return _timing.spawn_self(__file__, args, timeout, env=env, unset=unset)


def _median(entries, key="cold_s"):
    values = [e[key] for e in entries if isinstance(e, dict) and e.get(key) is not None and "error" not in e]
    return statistics.median(values) if values else None


def _warm_median(entries):
    values = [e["warm"]["median_s"] for e in entries if isinstance(e, dict) and e.get("warm", {}).get("median_s") is not None]
    return statistics.median(values) if values else None


def _ratio(a, b):
    return None if a is None or b is None or b == 0 else a / b


def _fmt(v, unit="s"):
    if v is None:
        return "-"
    return f"{v:.3f} {unit}" if v < 10 else f"{v:.1f} {unit}"


def run_gaussian(args, tmp, results):
    data = os.path.join(tmp, "gauss.npz")
    make_gaussian_data(data)
    cold_reps = 1 if args.quick else args.cold_repeats
    warm_reps = 3 if args.quick else args.repeats
    ours = [_spawn(["ours_gauss", data, GAUSS["seeds"], warm_reps if i == 0 else 0], args.timeout) for i in range(cold_reps)]
    hmml = {}
    for label, env, unset in _timing.HMMLEARN_THREAD_SETTINGS:
        reps = 1 if args.quick else max(1, cold_reps - 1)
        hmml[label] = [_spawn(["hmmlearn_gauss", data, GAUSS["seeds"]], args.hmmlearn_timeout, env=env, unset=unset) for _ in range(reps)]
    dyn = [_spawn(["dynamax_gauss", data, GAUSS["seeds"], warm_reps if i == 0 else 0], args.timeout) for i in range(1 if args.quick else max(1, cold_reps - 1))]
    hmml_medians = {label: _median(v) for label, v in hmml.items()}
    best_label = min((l for l in hmml_medians if hmml_medians[l] is not None), key=lambda l: hmml_medians[l], default=None)
    summary = {
        "ours_cold_s": _median(ours),
        "ours_warm_s": _warm_median(ours),
        "hmmlearn_s": hmml_medians.get(best_label) if best_label else None,
        "hmmlearn_setting": best_label,
        "hmmlearn_by_setting_s": hmml_medians,
        "dynamax_cold_s": _median(dyn),
        "dynamax_warm_s": _warm_median(dyn),
    }
    summary["speedup_cold_vs_hmmlearn"] = _ratio(summary["hmmlearn_s"], summary["ours_cold_s"])
    summary["speedup_cold_vs_dynamax_cold"] = _ratio(summary["dynamax_cold_s"], summary["ours_cold_s"])
    summary["speedup_warm_vs_dynamax_warm"] = _ratio(summary["dynamax_warm_s"], summary["ours_warm_s"])
    summary["targets_met"] = {
        ">=3x hmmlearn (cold)": (summary["speedup_cold_vs_hmmlearn"] or 0) >= 3,
        ">=9x dynamax cold": (summary["speedup_cold_vs_dynamax_cold"] or 0) >= 9,
        "warm <= dynamax warm": (summary["speedup_warm_vs_dynamax_warm"] or 0) >= 1,
    }
    results["gaussian"] = {"problem": GAUSS, "ours": ours, "hmmlearn": hmml, "dynamax": dyn, "summary": summary}


def run_flow(args, results):
    import cflow_jax as cj

    if not hasattr(cj, "CFlowHMMConfig"):
        results["flow"] = {"skipped": "cflow_jax has no CFlowHMMConfig yet"}
        return
    sweep = [_spawn(["ours_flow", "sweep"], args.flow_timeout) for _ in range(1)]
    loop = [_spawn(["ours_flow", "loop"], args.flow_timeout)] if not args.skip_flow_loop else []
    summary = {"sweep_cold_s": _median(sweep), "one_by_one_cold_s": _median(loop)}
    summary["speedup_vs_one_by_one"] = _ratio(summary["one_by_one_cold_s"], summary["sweep_cold_s"])
    summary["under_3_minutes"] = summary["sweep_cold_s"] is not None and summary["sweep_cold_s"] < 180
    results["flow"] = {"problem": "LASA GShape training split, CFlowHMMConfig defaults, K=3..9 x 5 seeds", "sweep": sweep, "one_by_one": loop, "summary": summary}


def run_scaling(args, tmp, results):
    rows = []
    warm_reps = 2 if args.quick else 3
    base = os.path.join(tmp, "gauss.npz")
    if not os.path.exists(base):
        make_gaussian_data(base)
    for seeds in (5, 10, 20):
        r = _spawn(["ours_gauss", base, seeds, warm_reps], args.timeout)
        rows.append({"members": 7 * seeds, "sequences": GAUSS["R"], "cold_s": r.get("cold_s"), "warm_s": r.get("warm", {}).get("median_s"), "raw": r})
    for n in (300, 3000):
        path = os.path.join(tmp, f"gauss_{n}.npz")
        make_gaussian_data(path, num_sequences=n)
        r = _spawn(["ours_gauss", path, GAUSS["seeds"], warm_reps], args.timeout)
        rows.append({"members": 35, "sequences": n, "cold_s": r.get("cold_s"), "warm_s": r.get("warm", {}).get("median_s"), "raw": r})
    results["scaling"] = rows


def print_table(results):
    g = results.get("gaussian")
    if g:
        s = g["summary"]
        print("\nGaussian sweep: 35 HMMs (K=3..9 x 5 seeds), R=30, T=8, D=8, 50 EM iterations each")
        print(f"  {'':34s} {'median':>10s}  {'ours is':>10s}")
        print(f"  {'cj.sweep cold (fresh process)':34s} {_fmt(s['ours_cold_s']):>10s}")
        print(f"  {'cj.sweep warm':34s} {_fmt(s['ours_warm_s']):>10s}")
        for label, v in s["hmmlearn_by_setting_s"].items():
            r = _ratio(v, s["ours_cold_s"])
            print(f"  {'hmmlearn loop, ' + label:34s} {_fmt(v):>10s}  {('%.1fx faster (cold)' % r) if r else '-':>10s}")
        r = s["speedup_cold_vs_dynamax_cold"]
        print(f"  {'dynamax cold (7 compilations)':34s} {_fmt(s['dynamax_cold_s']):>10s}  {('%.1fx faster (cold)' % r) if r else '-':>10s}")
        r = s["speedup_warm_vs_dynamax_warm"]
        print(f"  {'dynamax warm':34s} {_fmt(s['dynamax_warm_s']):>10s}  {('%.2fx (warm/warm)' % r) if r else '-':>10s}")
        print("  targets:", ", ".join(f"{k}: {'met' if v else 'MISSED'}" for k, v in s["targets_met"].items()))
    f = results.get("flow")
    if f:
        if "skipped" in f:
            print("\nC-FlowHMM sweep: skipped -", f["skipped"])
        else:
            s = f["summary"]
            print("\nC-FlowHMM sweep (LASA GShape training split, K=3..9 x 5 seeds, default CFlowHMMConfig)")
            print(f"  cj.sweep cold: {_fmt(s['sweep_cold_s'])}   35 x cj.fit one by one: {_fmt(s['one_by_one_cold_s'])}   "
                  f"speed-up: {('%.1fx' % s['speedup_vs_one_by_one']) if s['speedup_vs_one_by_one'] else '-'}   under 3 min: {s['under_3_minutes']}")
    rows = results.get("scaling")
    if rows:
        print("\nScaling of the Gaussian sweep (T=8, D=8, 50 iterations)")
        print(f"  {'members':>8s} {'sequences':>10s} {'cold':>10s} {'warm':>10s}")
        for r in rows:
            print(f"  {r['members']:>8d} {r['sequences']:>10d} {_fmt(r['cold_s']):>10s} {_fmt(r['warm_s']):>10s}")


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", default=None, help="write the results as JSON here")
    p.add_argument("--quick", action="store_true", help="one cold run per row, fewer warm repeats")
    p.add_argument("--only", choices=("gaussian", "flow", "scaling"), action="append", help="run only these parts (repeatable)")
    p.add_argument("--cold-repeats", type=int, default=3)
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--timeout", type=float, default=600)
    p.add_argument("--hmmlearn-timeout", type=float, default=300)
    p.add_argument("--flow-timeout", type=float, default=1200)
    p.add_argument("--skip-flow-loop", action="store_true", help="do not time the 35 one-by-one C-FlowHMM fits")
    p.add_argument("--worker", nargs=argparse.REMAINDER, help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.worker:
        name, *rest = args.worker
        _timing.emit(WORKERS[name](*rest))
        return
    parts = args.only or ["gaussian", "flow", "scaling"]
    results = {"machine_before": _timing.machine_info()}
    tmp = tempfile.mkdtemp(prefix="bench_sweep_")
    start = time.perf_counter()
    if "gaussian" in parts:
        run_gaussian(args, tmp, results)
    if "flow" in parts:
        run_flow(args, results)
    if "scaling" in parts:
        run_scaling(args, tmp, results)
    results["machine_after"] = _timing.machine_info()
    results["total_s"] = time.perf_counter() - start
    print_table(results)
    if args.out:
        _timing.write_json(args.out, results)
        print(f"\nwrote {args.out}")


if __name__ == "__main__":
    main()
