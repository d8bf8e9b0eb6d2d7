"""What a user waits for first: fresh-process first calls, with an empty and a filled compilation cache,
beside hmmlearn and dynamax; tracing vs compile time; and the HiddenMarkovModels.jl comparison setting.

    .venv/bin/python benchmarks/bench_startup.py [--repeats 3] [--out startup.json]

1. First calls. Every row is a fresh process (nothing imported or compiled before it) that
   times ONE call, imports and data generation excluded: "empty" with a new cache directory,
   "filled" with the directory the empty run left. Rows: cj.fit Gaussian (K=9, 200 x 100 x 8,
   20 EM iterations), cj.fit C-FlowHMM (K=5, 12 sequences x 10 x 4, capacity="auto" by demo),
   cj.log_likelihood (after an untimed fit), cj.sweep (Gaussian, K = 3..9 x 2 seeds, 50 x 100 x 8),
   the CLI `cflow-jax fit` (whole process), hmmlearn's GaussianHMM fit (its own k-means start,
   one OpenBLAS thread) and dynamax's fit_em (its own k-means start) on the Gaussian data.
2. Tracing vs compilation of the programs behind those calls (jax.jit(...).trace / lower / compile).
3. The HiddenMarkovModels.jl benchmark setting (diagonal Gaussian, K=8, D=1, 50 sequences x 100,
   float64): forward, forward-backward, 5 Baum-Welch iterations, warm medians, ours and hmmlearn;
   their published medians (HMMs.jl 1.19 / 1.95 / 12.5 ms, hmmlearn 3.15 / 4.43 / 28.1 ms) give
   the ratio hmmlearn / HMMs.jl to read ours against.
4. The fit programs' compiler options (``cflow_jax._utils.fit_compile``): first and second call of cj.fit
   (Gaussian as in 1; C-FlowHMM K=5, 12 x 10 x 4, capacity="fixed") in fresh processes, cache
   off, with CFLOW_JAX_FAST_COMPILE on (legacy CPU emitters, the default) and off (XLA's defaults).
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import _timing  # noqa: E402

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
HMMSJL_PUBLISHED_MS = {"HMMs.jl": (1.19, 1.95, 12.5), "hmmlearn": (3.15, 4.43, 28.1)}
TASKS = ("gauss_fit", "cflow_fit", "log_likelihood", "sweep")


def _gauss_data(n=200):
    import numpy as np

    rng = np.random.default_rng(0)
    return rng.normal(size=(n, 100, 8)) + np.linspace(0, 4, 100)[None, :, None]


def _cflow_data():
    """12 sequences x 10 keyframes x 4 features, a drift along time (4 demos of 3 sequences)."""
    import numpy as np

    rng = np.random.default_rng(1)
    return rng.normal(size=(12, 10, 4)) + np.linspace(0, 3, 10)[None, :, None]


def _call(task):
    """(the first call to time, as a thunk) for one task; data and untimed set-up done here."""
    import numpy as np

    import cflow_jax as cj

    if task == "gauss_fit":
        demos = cj.Demos.from_sequences(_gauss_data())
        return lambda: cj.fit(cj.GaussianHMMConfig(num_states=9, max_iters=20, tol=0.0), demos, key=0)
    if task in ("cflow_fit", "cflow_fixed_fit"):
        x = _cflow_data()
        if task == "cflow_fixed_fit":
            return lambda: cj.fit(cj.CFlowHMMConfig(num_states=5, capacity="fixed"), x, key=0)
        return lambda: cj.fit(cj.CFlowHMMConfig(num_states=5), x, key=0, groups=np.repeat(np.arange(4), 3))
    if task == "log_likelihood":
        model = cj.fit(cj.GaussianHMMConfig(num_states=9, max_iters=20, tol=0.0), _gauss_data(), key=0)
        test = _gauss_data(37) * 1.1
        return lambda: cj.log_likelihood(model, test)
    if task == "sweep":
        demos = cj.Demos.from_sequences(_gauss_data(50))
        return lambda: cj.sweep(cj.GaussianHMMConfig(num_states=9, max_iters=20, init="kmeans"), demos, num_states=range(3, 10), seeds=range(2))
    raise ValueError(task)


def _timed_calls(task, calls):
    """Seconds of each of ``calls`` successive calls of a task's thunk, in one process."""
    import jax

    fn = _call(task)
    times = []
    for _ in range(calls):
        t = time.perf_counter()
        jax.block_until_ready(jax.tree_util.tree_leaves(fn()))
        times.append(time.perf_counter() - t)
    return times


def worker_first(task):
    return {"first_s": _timed_calls(task, 1)[0]}


def worker_first_second(task):
    first, second = _timed_calls(task, 2)
    return {"first_s": first, "second_s": second}


def worker_hmmlearn():
    import numpy as np
    from hmmlearn.hmm import GaussianHMM

    x = _gauss_data()
    t = time.perf_counter()
    GaussianHMM(n_components=9, covariance_type="full", n_iter=20, tol=-np.inf, random_state=0).fit(x.reshape(-1, 8), lengths=[100] * 200)
    return {"first_s": time.perf_counter() - t}


def worker_dynamax():
    import jax
    import jax.numpy as jnp
    from dynamax.hidden_markov_model import GaussianHMM

    x = jnp.asarray(_gauss_data(), jnp.float32)
    t = time.perf_counter()
    hmm = GaussianHMM(9, 8)
    params, props = hmm.initialize(jax.random.PRNGKey(0), method="kmeans", emissions=x)
    jax.block_until_ready(hmm.fit_em(params, props, x, num_iters=20, verbose=False))
    return {"first_s": time.perf_counter() - t}


def worker_stages():
    """Trace, lower and compile seconds of cj.fit's program (start + EM) and the forward program (Gaussian, C-FlowHMM)."""
    import jax
    import numpy as np

    import cflow_jax as cj
    from cflow_jax import em
    from cflow_jax.model import hmm

    out = {}
    rng = np.random.default_rng(1)
    data = {"gaussian": (cj.GaussianHMMConfig(num_states=9, max_iters=20, tol=0.0), _gauss_data()),
            "cflow": (cj.CFlowHMMConfig(num_states=5, capacity="fixed"), rng.normal(size=(12, 10, 4)))}
    for name, (cfg, x) in data.items():
        demos = cj.Demos.from_sequences(x)
        model, _ = em.starting_model(cfg, demos, jax.random.PRNGKey(0), None)
        program_config, rule = em.stopping_program(cfg, demos.x.dtype)
        fit_args = (program_config, jax.random.PRNGKey(0), demos.x, demos.lengths, *em.fit_standardizer(demos))
        for label, jitted, args, kwargs in (
            ("fit program", em._start_and_run_jit, fit_args, dict(freeze=(), progress=False, rule=rule)),
            ("forward program", hmm._log_likelihood, (hmm.scoring_model(model), demos), {}),
        ):
            t0 = time.perf_counter()
            traced = jitted.trace(*args, **kwargs)
            t1 = time.perf_counter()
            lowered = traced.lower()
            t2 = time.perf_counter()
            lowered.compile()
            t3 = time.perf_counter()
            out[f"{name} {label}"] = {"trace_s": t1 - t0, "lower_s": t2 - t1, "compile_s": t3 - t2}
    return out


def _hmmsjl_data():
    import numpy as np

    rng = np.random.default_rng(2)
    return rng.normal(size=(50, 100, 1)) + np.sin(np.linspace(0, 6, 100))[None, :, None]


def worker_hmmsjl_ours(repeats):
    import jax

    jax.config.update("jax_enable_x64", True)
    import cflow_jax as cj

    demos = cj.Demos.from_sequences(_hmmsjl_data())
    cfg = cj.GaussianHMMConfig(num_states=8, max_iters=5, tol=0.0)
    model = cj.fit(cfg, demos, key=0)
    rows = {
        "forward": lambda: cj.log_likelihood(model, demos),
        "forward-backward": lambda: cj.posteriors(model, demos),
        "5 Baum-Welch iterations": lambda: cj.fit(cfg, demos, key=0),
    }
    return {k: _timing.summary(_timing.time_repeats(lambda f=f: jax.block_until_ready(jax.tree_util.tree_leaves(f())), repeats, 2))["median_s"] for k, f in rows.items()}


def worker_hmmsjl_hmmlearn(repeats):
    import numpy as np
    from hmmlearn.hmm import GaussianHMM

    x = _hmmsjl_data()
    flat, lengths = x.reshape(-1, 1), [100] * 50
    m = GaussianHMM(n_components=8, covariance_type="diag", n_iter=5, tol=-np.inf, random_state=0).fit(flat, lengths)

    def bw():
        fresh = GaussianHMM(n_components=8, covariance_type="diag", n_iter=5, tol=-np.inf, init_params="", params="stmc")
        fresh.startprob_, fresh.transmat_, fresh.means_, fresh.covars_ = m.startprob_, m.transmat_, m.means_, m._covars_
        return fresh.fit(flat, lengths)

    rows = {"forward": lambda: m.score(flat, lengths), "forward-backward": lambda: m.score_samples(flat, lengths), "5 Baum-Welch iterations": bw}
    return {k: _timing.summary(_timing.time_repeats(f, repeats, 2))["median_s"] for k, f in rows.items()}


WORKERS = {"first": worker_first, "first_second": worker_first_second, "hmmlearn": worker_hmmlearn, "dynamax": worker_dynamax, "stages": worker_stages,
           "hmmsjl_ours": worker_hmmsjl_ours, "hmmsjl_hmmlearn": worker_hmmsjl_hmmlearn}
ONE_THREAD = {"OPENBLAS_NUM_THREADS": "1", "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}


def _spawn(args, cache="off", timeout=900, fast_compile="on"):
    env = {**ONE_THREAD, "PYTHONPATH": ROOT, "JAX_PLATFORMS": os.environ.get("JAX_PLATFORMS", "cpu"), "CFLOW_JAX_CACHE_DIR": cache,
           "CFLOW_JAX_FAST_COMPILE": fast_compile}
    return _timing.spawn_self(__file__, args, timeout, env=env, unset=("JAX_COMPILATION_CACHE_DIR",))


def _cli_fit(cache, tmp):
    data = os.path.join(tmp, "demos.npz")
    if not os.path.exists(data):
        import numpy as np

        np.savez(data, x=_gauss_data(30)[:, :20, :4], lengths=np.full(30, 20))
    env = {**os.environ, **ONE_THREAD, "PYTHONPATH": ROOT, "CFLOW_JAX_CACHE_DIR": cache}
    t = time.perf_counter()
    subprocess.run([sys.executable, "-m", "cflow_jax.cli", "fit", "--data", data, "--model", "hmm", "--num-states", "5",
                    "--out", os.path.join(tmp, "model"), "--overwrite"], env=env, check=True, capture_output=True)
    return time.perf_counter() - t


def run(repeats: int) -> dict:
    out = {"machine": _timing.machine_info(), "first_call": {}, "stages": None, "hmmsjl": None}
    tmp = tempfile.mkdtemp(prefix="bench_startup_")
    for task in TASKS + ("cli_fit",):
        rows = {"empty": [], "filled": []}
        for r in range(repeats):
            cache = os.path.join(tmp, f"{task}_{r}")
            for state in ("empty", "filled"):
                if task == "cli_fit":
                    rows[state].append(_cli_fit(cache, tmp))
                else:
                    rows[state].append(_spawn(["first", task], cache).get("first_s"))
        out["first_call"][task] = {k: _timing.summary([v for v in vs if v is not None])["median_s"] for k, vs in rows.items()}
        print(task, out["first_call"][task], flush=True)
    for ref in ("hmmlearn", "dynamax"):
        out["first_call"][ref] = {"empty": _timing.summary([_spawn([ref]).get("first_s") for _ in range(repeats)])["median_s"]}
        print(ref, out["first_call"][ref], flush=True)
    out["stages"] = _spawn(["stages"])
    out["hmmsjl"] = {"ours": _spawn(["hmmsjl_ours", 20]), "hmmlearn": _spawn(["hmmsjl_hmmlearn", 20])}
    out["fast_compile"] = run_fast_compile(repeats)
    return out


def run_fast_compile(repeats: int) -> dict:
    out = {}
    for task in ("gauss_fit", "cflow_fixed_fit"):
        for switch in ("on", "off"):
            runs = [_spawn(["first_second", task], fast_compile=switch) for _ in range(repeats)]
            out[f"{task} {switch}"] = {k: _timing.summary([r[k] for r in runs if k in r])["median_s"] for k in ("first_s", "second_s")}
            print(task, switch, out[f"{task} {switch}"], flush=True)
    return out


def report(res: dict) -> str:
    if "first_call" not in res:
        return _fast_compile_table(res["fast_compile"])
    fc = res["first_call"]
    hl = fc["hmmlearn"]["empty"]
    lines = ["| first call, fresh process | empty cache | filled cache |", "|---|---|---|"]
    for task, row in fc.items():
        filled = row.get("filled")
        lines.append(f"| {task} | {row['empty']:.2f} s | " + (f"{filled:.2f} s |" if filled else "|"))
    g = fc["gauss_fit"]
    lines += ["", f"Gaussian fit vs hmmlearn's fit: empty {hl / g['empty']:.1f}x faster, filled {hl / g['filled']:.1f}x; "
              f"CLI fit second / first run: {fc['cli_fit']['filled'] / fc['cli_fit']['empty']:.0%}", ""]
    lines += ["| program | trace s | lower s | compile s |", "|---|---|---|---|"]
    lines += [f"| {k} | {v['trace_s']:.2f} | {v['lower_s']:.2f} | {v['compile_s']:.2f} |" for k, v in res["stages"].items() if isinstance(v, dict)]
    ours, theirs = res["hmmsjl"]["ours"], res["hmmsjl"]["hmmlearn"]
    lines += ["", "| HMMs.jl setting (ms, warm medians) | ours | hmmlearn (here) | hmmlearn / ours | published hmmlearn / HMMs.jl |", "|---|---|---|---|---|"]
    for i, row in enumerate(("forward", "forward-backward", "5 Baum-Welch iterations")):
        pub = HMMSJL_PUBLISHED_MS["hmmlearn"][i] / HMMSJL_PUBLISHED_MS["HMMs.jl"][i]
        lines.append(f"| {row} | {ours[row] * 1e3:.2f} | {theirs[row] * 1e3:.2f} | {theirs[row] / ours[row]:.1f}x | {pub:.1f}x |")
    return "\n".join(lines) + "\n\n" + _fast_compile_table(res["fast_compile"])


def _fast_compile_table(rows: dict) -> str:
    lines = ["| cj.fit, CFLOW_JAX_FAST_COMPILE | first call | second call |", "|---|---|---|"]
    return "\n".join(lines + [f"| {k} | {v['first_s']:.2f} s | {v['second_s']:.2f} s |" for k, v in rows.items()])


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--out")
    p.add_argument("--only-fast-compile", action="store_true", help="section 4 alone")
    p.add_argument("--worker", nargs="+", help=argparse.SUPPRESS)
    args = p.parse_args()
    if args.worker:
        name, *rest = args.worker
        _timing.emit(WORKERS[name](*[int(a) if a.isdigit() else a for a in rest]))
        return
    res = {"fast_compile": run_fast_compile(args.repeats)} if args.only_fast_compile else run(args.repeats)
    print(report(res))
    if args.out:
        _timing.write_json(args.out, res)


if __name__ == "__main__":
    main()
