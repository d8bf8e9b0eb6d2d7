"""What bucketed padding costs a warm scoring call, and what it saves: ``cj.log_likelihood`` against
the same call without padding (the previous public path: input checks + the jitted program).

    .venv/bin/python benchmarks/bench_buckets.py [--repeats 25]

Gaussian HMM, K=9; batches (R, T_max, D) below and above ``data.buckets.MAX_PADDED_ELEMENTS``
(only batches up to it are padded). Warm medians in one process; "compile" is the first call
of a new shape (R + 1 sequences) without padding (what a fold or test set of another size used to cost).
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

SHAPES = ((13, 11, 4), (50, 21, 4), (100, 50, 8), (200, 100, 16))


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--repeats", type=int, default=25)
    args = p.parse_args()
    os.environ["CFLOW_JAX_CACHE_DIR"] = "off"  # a new shape compiles (not loaded from an earlier run's cache)
    import jax
    import numpy as np

    import cflow_jax as cj
    from cflow_jax.data.buckets import pad_to_buckets
    from cflow_jax.data.demos import as_demos
    from cflow_jax.model import hmm

    rng = np.random.default_rng(0)
    print("| R x T_max x D | padded to | bucketed call ms | unpadded call ms | first unpadded call of the shape s |")
    print("|---|---|---|---|---|")
    for r, t, d in SHAPES:
        demos = cj.Demos.from_sequences(rng.normal(size=(r, t, d)).astype(np.float32))
        model = cj.fit(cj.GaussianHMMConfig(num_states=9, max_iters=2, tol=0.0), demos, key=0)
        plain = hmm.scoring_model(model)

        def unpadded():
            checked = as_demos(demos)
            return jax.block_until_ready(hmm._log_likelihood(plain, cj.Demos(x=jax.numpy.asarray(checked.x), lengths=checked.lengths)))

        def bucketed():
            return jax.block_until_ready(cj.log_likelihood(model, demos))

        bucketed()
        unpadded()
        other = cj.Demos.from_sequences(rng.normal(size=(r + 1, t, d)).astype(np.float32))  # a shape not seen yet
        start = time.perf_counter()
        jax.block_until_ready(hmm._log_likelihood(plain, other))
        compile_s = time.perf_counter() - start
        tb, tu = [], []
        for _ in range(args.repeats):
            for fn, out in ((bucketed, tb), (unpadded, tu)):
                start = time.perf_counter()
                fn()
                out.append(time.perf_counter() - start)
        shape = pad_to_buckets(demos).x.shape
        print(f"| {r} x {t} x {d} | {shape[0]} x {shape[1]} | {1e3 * statistics.median(tb):.2f} | {1e3 * statistics.median(tu):.2f} | {compile_s:.2f} |")


if __name__ == "__main__":
    main()
