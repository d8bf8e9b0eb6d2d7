"""A C-FlowHMM K sweep on CPU: the strategies of ``cj.sweep`` against fitting the members one by one.

    .venv/bin/python benchmarks/bench_flow_sweep.py [--repeats 2] [--shape GShape] [--capacity auto]

14 members (K = 3..9 x 2 seeds, ``CFlowHMMConfig(capacity="fixed")``, or with ``--capacity
auto`` the default C-FlowHMM choosing its capacity by the demo ids, sweep and fits alike) on
one LASA shape's training split (2 of 7 demos). Every row is a fresh process with the compilation cache off
(what a user waits for the first time), data loading excluded:

  loop     cj.sweep(strategy="loop"), the CPU default: one compiled K_max-slot program run
           one member at a time (each stops on its own criterion)
  vmap     cj.sweep(strategy="vmap"): all members as one batched program
  cj.fit   the 14 models fitted one by one (one compiled program per K)

Every row checks that it ran the same EM iterations per member as the others.
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import _timing  # noqa: E402

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
ROWS = ("loop", "vmap", "cj.fit")


def worker(row: str, shape: str, capacity: str) -> dict:
    import jax
    import numpy as np

    import cflow_jax as cj

    data = cj.datasets.lasa_keyframes(shape, jax.random.PRNGKey(0))
    train, _ = cj.datasets.train_test_split(data, jax.random.PRNGKey(1))
    cfg = cj.CFlowHMMConfig(num_states=9, capacity=capacity)
    groups = train.success_ids if capacity == "auto" else None
    ks, seeds = range(3, 10), range(2)
    start = time.perf_counter()
    if row == "cj.fit":
        fits = [cj.fit(cfg.replace(num_states=k), train.success, key=jax.random.PRNGKey(s), groups=groups) for k in ks for s in seeds]
        iterations = [int(m.info.iterations) for m in fits]
    else:
        res = cj.sweep(cfg, train.success, num_states=ks, seeds=seeds, strategy=row, groups=groups)
        iterations = np.asarray(res.iterations).ravel().tolist()
    return {"seconds": time.perf_counter() - start, "iterations": iterations}


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--repeats", type=int, default=2)
    p.add_argument("--shape", default="GShape")
    p.add_argument("--capacity", choices=("fixed", "auto"), default="fixed")
    p.add_argument("--rows", nargs="+", choices=ROWS, default=list(ROWS))
    p.add_argument("--library", default=ROOT, help="the directory holding the cflow_jax package to time (default: this checkout)")
    p.add_argument("--worker", nargs=3, help=argparse.SUPPRESS)
    args = p.parse_args()
    if args.worker:
        _timing.emit(worker(*args.worker))
        return
    env = {"PYTHONPATH": os.path.abspath(args.library), "CFLOW_JAX_CACHE_DIR": "off", "JAX_PLATFORMS": os.environ.get("JAX_PLATFORMS", "cpu")}
    rows = [r for r in ROWS if r in args.rows]
    times, iterations = {r: [] for r in rows}, {}
    for _ in range(args.repeats):
        for row in rows:
            out = _timing.spawn_self(__file__, [row, args.shape, args.capacity], timeout=3600, env=env)
            if "error" in out:
                raise SystemExit(f"{row}: {out['error']}")
            times[row].append(out["seconds"])
            iterations.setdefault(row, out["iterations"])
    same = len({tuple(v) for v in iterations.values()}) == 1
    fit = statistics.median(times["cj.fit"]) if "cj.fit" in times else float("nan")
    print(f"C-FlowHMM sweep, capacity={args.capacity}, {args.shape}, K = 3..9 x 2 seeds, fresh processes, median of {args.repeats}; same iterations: {same}")
    print("| row | median s | / cj.fit one by one |\n|---|---|---|")
    for row in rows:
        med = statistics.median(times[row])
        print(f"| {row} | {med:.1f} | {med / fit:.2f}x |")
    print(_timing.machine_info())


if __name__ == "__main__":
    main()
