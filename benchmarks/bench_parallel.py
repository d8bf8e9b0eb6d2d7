"""Parallel-in-time inference (associative scans, ``method="parallel"``) against the sequential scan.

    .venv/bin/python benchmarks/bench_parallel.py --out results/bench_parallel.json [--quick]

Inference alone, on random (N, T, K) float32 log-likelihoods (no emission term): the forward
log-likelihood (``log_marginal``), the smoother (``smoother``: posteriors and transition counts)
and Viterbi, each jitted and vmapped over the N sequences. For every (what, K, T, N) one fresh
subprocess times the sequential pass and then the parallel one: the first call (compilation
included; the persistent compilation cache is off) and the median of ``--repeats`` later calls.
"""

from __future__ import annotations

import argparse
import json
import os
import sys

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import _timing  # noqa: E402

WHAT = ("forward", "smoother", "viterbi")


def worker(what, k, t, n, repeats):
    os.environ.setdefault("JAX_PLATFORMS", "cpu")
    os.environ["CFLOW_JAX_CACHE_DIR"] = "off"
    import jax
    import jax.numpy as jnp
    import numpy as np

    from cflow_jax import inference
    from cflow_jax.inference import parallel as parallel_inference

    rng = np.random.default_rng(0)
    log_init = jnp.log(jnp.asarray(rng.dirichlet(np.ones(k)), jnp.float32))
    log_trans = jnp.log(jnp.asarray(rng.dirichlet(np.ones(k), size=k) + 2 * np.eye(k), jnp.float32))
    log_trans = log_trans - jax.nn.logsumexp(log_trans, axis=1, keepdims=True)
    log_likes = jnp.asarray(rng.normal(scale=2.0, size=(n, t, k)), jnp.float32)
    lengths = jnp.full((n,), t, jnp.int32)
    out = {}
    for method, module in (("sequential", inference), ("parallel", parallel_inference)):
        fn = {"forward": module.log_marginal, "smoother": module.smoother, "viterbi": module.viterbi}[what]
        program = jax.jit(jax.vmap(fn, in_axes=(None, None, 0, 0)))
        call = lambda program=program: jax.block_until_ready(program(log_init, log_trans, log_likes, lengths))
        first, result = _timing.time_call(call)
        row = _timing.summary(_timing.time_repeats(call, repeats=repeats, warmup=0))
        row["first_call_s"] = first
        leaf = result.log_marginal if what == "smoother" else result
        row["check"] = float(np.sum(np.asarray(leaf, np.float64)))
        out[method] = row
    return out


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", help="write the results as JSON here")
    p.add_argument("--what", nargs="+", default=list(WHAT), choices=WHAT)
    p.add_argument("--states", nargs="+", type=int, default=[3, 9])
    p.add_argument("--steps", nargs="+", type=int, default=[100, 1000, 10_000, 100_000])
    p.add_argument("--num-sequences", nargs="+", type=int, default=[1, 8])
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--timeout", type=float, default=900.0, help="seconds per subprocess")
    p.add_argument("--quick", action="store_true", help="forward and smoother, K=3 and 9, one sequence, 3 repeats")
    p.add_argument("--worker", nargs=argparse.REMAINDER, help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.worker:
        what, k, t, n, repeats = args.worker
        _timing.emit(worker(what, int(k), int(t), int(n), int(repeats)))
        return
    if args.quick:
        args.what, args.num_sequences, args.repeats = ["forward", "smoother"], [1], 3

    results = {"machine_before": _timing.machine_info(), "rows": []}
    lines = [
        f"{'what':9s} {'K':>3s} {'T':>7s} {'N':>3s} {'sequential ms':>14s} {'parallel ms':>12s} {'par / seq':>10s} "
        f"{'seq first s':>12s} {'par first s':>12s}"
    ]
    print(lines[0], flush=True)
    for what in args.what:
        for k in args.states:
            for t in args.steps:
                for n in args.num_sequences:
                    r = _timing.spawn_self(__file__, [what, k, t, n, args.repeats], args.timeout)
                    results["rows"].append({"what": what, "K": k, "T": t, "N": n, **r})
                    if "error" in r:
                        lines.append(f"{what:9s} {k:3d} {t:7d} {n:3d} {r['error'][:80]}")
                    else:
                        s, q = r["sequential"], r["parallel"]
                        lines.append(
                            f"{what:9s} {k:3d} {t:7d} {n:3d} {s['median_s'] * 1e3:14.2f} {q['median_s'] * 1e3:12.2f} "
                            f"{q['median_s'] / s['median_s']:9.2f}x {s['first_call_s']:12.2f} {q['first_call_s']:12.2f}"
                        )
                    print(lines[-1], flush=True)
    results["machine_after"] = _timing.machine_info()
    lb, la = results["machine_before"].get("load_average_1_5_15"), results["machine_after"].get("load_average_1_5_15")
    lines.append(f"load average before {lb}, after {la}")
    results["table"] = "\n".join(lines)
    print(lines[-1])
    if args.out:
        _timing.write_json(args.out, results)
        print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
