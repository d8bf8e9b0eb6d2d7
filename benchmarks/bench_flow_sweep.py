"""A C-FlowHMM K sweep on CPU: the strategies of ``cj.sweep`` against fitting the members one by one.

    .venv/bin/python benchmarks/bench_flow_sweep.py [--repeats 2] [--shape GShape]

14 members (K = 3..9 x 2 seeds, ``CFlowHMMConfig(capacity="fixed")``) on one LASA shape's
training split (2 of 7 demos). Every row is a fresh process with the compilation cache off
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


def worker(row: str, shape: str) -> dict:
    import jax
    import numpy as np

    import cflow_jax as cj

    data = cj.datasets.lasa_keyframes(shape, jax.random.PRNGKey(0))
    train, _ = cj.datasets.train_test_split(data, jax.random.PRNGKey(1))
    cfg = cj.CFlowHMMConfig(num_states=9, capacity="fixed")
    ks, seeds = range(3, 10), range(2)
    start = time.perf_counter()
    if row == "cj.fit":
        iterations = [int(cj.fit(cfg.replace(num_states=k), train.success, key=jax.random.PRNGKey(s)).info.iterations) for k in ks for s in seeds]
    else:
        res = cj.sweep(cfg, train.success, num_states=ks, seeds=seeds, strategy=row)
        iterations = np.asarray(res.iterations).ravel().tolist()
    return {"seconds": time.perf_counter() - start, "iterations": iterations}


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--repeats", type=int, default=2)
    p.add_argument("--shape", default="GShape")
    p.add_argument("--worker", nargs=2, help=argparse.SUPPRESS)
    args = p.parse_args()
    if args.worker:
        _timing.emit(worker(*args.worker))
        return
    env = {"PYTHONPATH": ROOT, "CFLOW_JAX_CACHE_DIR": "off", "JAX_PLATFORMS": os.environ.get("JAX_PLATFORMS", "cpu")}
    times, iterations = {r: [] for r in ROWS}, {}
    for _ in range(args.repeats):
        for row in ROWS:
            out = _timing.spawn_self(__file__, [row, args.shape], timeout=1800, env=env)
            if "error" in out:
                raise SystemExit(f"{row}: {out['error']}")
            times[row].append(out["seconds"])
            iterations.setdefault(row, out["iterations"])
    same = len({tuple(v) for v in iterations.values()}) == 1
    fit = statistics.median(times["cj.fit"])
    print(f"C-FlowHMM sweep, {args.shape}, K = 3..9 x 2 seeds, fresh processes, median of {args.repeats}; same iterations: {same}")
    print("| row | median s | / cj.fit one by one |\n|---|---|---|")
    for row in ROWS:
        med = statistics.median(times[row])
        print(f"| {row} | {med:.1f} | {med / fit:.2f}x |")
    print(_timing.machine_info())


if __name__ == "__main__":
    main()
