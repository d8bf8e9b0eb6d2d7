"""Benchmark of the flow emission families (a script, not a test).

1. One fit, K = 5, on 20 sequences of 8 keyframes, D = 4, for C-FlowHMM, GenHMM-2 and
   GenHMM-5 (default configs): cold = a fresh subprocess, import + compilation + fit;
   warm = the same fit again in that process with another key. Also how many fits
   stopped on the convergence criterion rather than the max_iters cap.
2. One flow M-step: a posterior-weighted Adam step on 240 points, D = 8, K = 9, 4 coupling
   layers of width 64 (one hidden layer, flowjax's default depth), ours against a
   flowjax ``coupling_flow`` with ``cond_dim = K`` on the same batch (every point paired
   with every state's one-hot code, weighted by its posterior). flowjax is optional
   (``pip install flowjax``); without it that row is skipped.

Prints a table and writes JSON with medians (default results/bench_flows.json).

    python benchmarks/bench_flows.py [--cold-repeats 3] [--warm-repeats 5] [--out PATH]
"""

from __future__ import annotations

import argparse
import os
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
os.environ.setdefault("JAX_PLATFORMS", "cpu")

from _timing import emit, machine_info, run_worker, summary, write_json  # noqa: E402

KINDS = ("cflow", "genhmm2", "genhmm5")


def _data(seed: int = 0, num_sequences: int = 20, length: int = 8, dim: int = 4):
    """Goal-directed keyframe trajectories: start -> goal along a curved path, plus noise."""
    import numpy as np

    rng = np.random.default_rng(seed)
    goal = rng.normal(size=dim)
    t = np.linspace(0.0, 1.0, length)[:, None]
    seqs = []
    for _ in range(num_sequences):
        start = goal + rng.normal(scale=3.0, size=dim)
        bend = rng.normal(scale=1.0, size=dim)
        seqs.append(start + (goal - start) * t + bend * np.sin(np.pi * t) + 0.2 * rng.normal(size=(length, dim)))
    return seqs


def _config(kind: str):
    import cflow_jax as cj

    if kind == "cflow":
        return cj.CFlowHMMConfig(num_states=5)
    return cj.GenHMMConfig(num_states=5, num_components=int(kind.removeprefix("genhmm")))


def worker_fit(kind: str, warm_repeats: int) -> None:
    """Runs in a fresh process: cold fit, then warm fits; emits JSON."""
    start = time.perf_counter()
    import jax
    import numpy as np

    import cflow_jax as cj

    seqs = _data()
    cfg = _config(kind)
    model = cj.fit(cfg, seqs, key=jax.random.PRNGKey(0))
    jax.block_until_ready(model.log_transition)
    cold = time.perf_counter() - start
    runs = [(int(model.info.iterations), bool(model.info.converged))]
    warm = []
    for r in range(warm_repeats):
        t0 = time.perf_counter()
        model = cj.fit(cfg, seqs, key=jax.random.PRNGKey(r + 1))
        jax.block_until_ready(model.log_transition)
        warm.append(time.perf_counter() - t0)
        runs.append((int(model.info.iterations), bool(model.info.converged)))
    ll = float(np.mean(np.asarray(cj.log_likelihood(model, seqs))))
    emit({"cold_s": cold, "warm_s": warm, "runs": runs, "train_ll": ll})


def bench_m_step(repeats: int = 9, steps: int = 50) -> dict:
    """Seconds per soft-weighted Adam step: ours (two bases, two activations) vs flowjax.

    The candidates are timed round-robin (one block of ``steps`` steps each, ``repeats``
    rounds), so a change of machine load hits them alike; medians over rounds.
    """
    import jax
    import jax.numpy as jnp
    import optax

    import cflow_jax as cj
    from cflow_jax.emissions import flow

    n, d, k = 240, 8, 9
    x = jax.random.normal(jax.random.PRNGKey(0), (n, d))
    w = jax.nn.softmax(2.0 * jax.random.normal(jax.random.PRNGKey(1), (n, k)), axis=-1)
    candidates = {}  # name -> (step, state)

    for name, kw in [
        ("ours (gaussian_init, tanh)", dict()),
        ("ours (standard base, tanh)", dict(base="standard")),
        ("ours (standard base, relu)", dict(base="standard", activation="relu")),
    ]:
        cfg = cj.CFlowHMMConfig(num_states=k, num_layers=4, hidden_width=64, hidden_layers=1, m_step_steps=1, **kw)
        params = flow.init_params(cfg, jax.random.PRNGKey(2), x, w)
        opt = flow.init_optimizer(cfg, params)
        step = jax.jit(lambda p, o, key, cfg=cfg: (*flow.m_step(cfg, p, o, x, w, key), jax.random.fold_in(key, 1)))
        candidates[name] = (step, (params, opt, jax.random.PRNGKey(3)))

    out = {}
    try:
        import equinox as eqx
        import paramax
        from flowjax.distributions import Normal
        from flowjax.flows import coupling_flow
    except ImportError as e:  # flowjax is optional
        out["flowjax coupling_flow (relu)"] = {"skipped": f"flowjax not installed ({e})"}
    else:
        dist = coupling_flow(jax.random.PRNGKey(4), base_dist=Normal(jnp.zeros(d)), cond_dim=k, flow_layers=4, nn_width=64, nn_depth=1)
        fparams, static = eqx.partition(dist, eqx.is_inexact_array, is_leaf=lambda leaf: isinstance(leaf, paramax.NonTrainable))
        xs = jnp.repeat(x, k, axis=0)  # (N K, D): every point with every state
        codes = jnp.tile(jnp.eye(k), (n, 1))
        weights = w.reshape(-1)
        tx = optax.adam(1e-3)

        def loss(p):
            model = paramax.unwrap(eqx.combine(p, static))
            return -jnp.sum(weights * model.log_prob(xs, codes)) / jnp.sum(weights)

        @jax.jit
        def fj_step(p, o, key):  # ours also draws input noise and clips; this step does not
            g = jax.grad(loss)(p)
            updates, o = tx.update(g, o, p)
            return optax.apply_updates(p, updates), o, key

        candidates["flowjax coupling_flow (relu)"] = (fj_step, (fparams, tx.init(fparams), jax.random.PRNGKey(5)))

    states = {}
    for name, (step, state) in candidates.items():  # compile and warm up
        states[name] = jax.block_until_ready(step(*state))
    times = {name: [] for name in candidates}
    for _ in range(repeats):
        for name, (step, _) in candidates.items():
            state = states[name]
            t0 = time.perf_counter()
            for _ in range(steps):
                state = step(*state)
            jax.block_until_ready(state)
            times[name].append((time.perf_counter() - t0) / steps)
            states[name] = state
    out.update({name: summary(t) for name, t in times.items()})
    return out


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--cold-repeats", type=int, default=3)
    parser.add_argument("--warm-repeats", type=int, default=5)
    parser.add_argument("--kinds", default=",".join(KINDS))
    parser.add_argument("--out", default=os.path.join("results", "bench_flows.json"), help="JSON output (default results/bench_flows.json, git-ignored)")
    parser.add_argument("--worker", nargs=2, metavar=("TASK", "KIND"), help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.worker:
        worker_fit(args.worker[1], args.warm_repeats)
        return

    results = {"machine": machine_info(), "fit": {}, "m_step": {}}
    print("fit, K = 5, 20 sequences x 8 keyframes, D = 4 (default configs)")
    print(f"{'model':<10} {'cold s (median)':>16} {'warm s (median)':>16} {'iterations':>22} {'stopped on criterion':>21}")
    for kind in args.kinds.split(","):
        workers = [
            run_worker([sys.executable, os.path.abspath(__file__), "--worker", "fit", kind, "--warm-repeats", str(args.warm_repeats if r == 0 else 0)])
            for r in range(args.cold_repeats)
        ]
        bad = [w["error"] for w in workers if "error" in w]
        if bad:
            print(f"{kind:<10} failed: {bad[0]}")
            results["fit"][kind] = {"error": bad[0]}
            continue
        cold = summary([w["cold_s"] for w in workers])
        warm = summary(workers[0]["warm_s"])
        runs = [tuple(r) for w in workers for r in w["runs"]]
        stopped = sum(c for _, c in runs)
        iters = sorted(i for i, _ in runs)
        results["fit"][kind] = {"cold": cold, "warm": warm, "iterations": iters, "stopped_on_criterion": stopped, "fits": len(runs),
                                "train_ll_per_demo": workers[0]["train_ll"]}
        print(f"{kind:<10} {cold['median_s']:>16.2f} {warm['median_s']:>16.3f} {str(iters):>22} {f'{stopped}/{len(runs)}':>21}")

    print("\none flow M-step (soft-weighted Adam step): 240 points, D = 8, K = 9, 4 layers of width 64")
    results["m_step"] = bench_m_step()
    for name, s in results["m_step"].items():
        print(f"  {name:<32} " + (f"{1e3 * s['median_s']:8.3f} ms (median of {s['n']})" if "median_s" in s else s["skipped"]))
    os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
    write_json(args.out, results)
    print(f"\nwrote {args.out}")


if __name__ == "__main__":
    main()
