"""Tuning State Traversal's defaults on the tuning pairs only (TUNE_PAIRS; Gaussian models).

Every variant is run on the same units (pairs x repeats x 1, 2, 3 target demos) as
``cflow-jax experiment transfer``, with the State Traversal and the target-only Gaussian HMM
monitored the same way (cross-fitted 2-D monitor). Prints mean cross-fitted macro-F1 with its
95 % t interval, ROC AUC and the state count per variant; --out writes the summaries as JSON.

    .venv/bin/python benchmarks/probes/tune_transfer.py                     # floors x transitions
    .venv/bin/python benchmarks/probes/tune_transfer.py --coverage 0.999 0.99999 --floors 0.5 0.75
    .venv/bin/python benchmarks/probes/tune_transfer.py --transitions drop --floors 0.5 0.75 0.9 \
        --coverage 0.99 0.999 0.99999 --alpha 0.1 0.3
"""

from __future__ import annotations

import argparse
import itertools
import json
import time

from cflow_jax.experiments import transfer


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--floors", nargs="+", type=float, default=[0.0, 0.25, 0.5, 0.75])
    parser.add_argument("--transitions", nargs="+", default=["drop", "mix"])
    parser.add_argument("--coverage", nargs="+", type=float, default=[0.99])
    parser.add_argument("--alpha", nargs="+", type=float, default=[0.3])
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--out")
    args = parser.parse_args(argv)
    results = {}
    for floor, trans, cov, alpha in itertools.product(args.floors, args.transitions, args.coverage, args.alpha):
        name = f"floor {floor} transitions {trans} coverage {cov} alpha {alpha}"
        kw = (("covariance_floor", floor), ("transitions", trans), ("coverage", cov), ("alpha", alpha))
        protocol = transfer.TransferProtocol(pairs=transfer.TUNE_PAIRS, repeats=args.repeats,
                                             models=("state traversal", "hmm target only"), traversal=kw)
        started = time.perf_counter()
        records = [{"by_n": {str(n): v for n, v in transfer.run_unit(s, t, r, protocol).items()}}
                   for s, t in protocol.pairs for r in range(protocol.repeats)]
        summary = transfer.summarize(records)["by_n"]
        results[name] = summary
        print(f"{name} ({time.perf_counter() - started:.0f} s)")
        for n in sorted(summary, key=int):
            a, b = summary[n]["state traversal"], summary[n]["hmm target only"]
            print(f"  n={n}: state traversal F1 {a['cross-fit f1']['mean']:.3f} ± {a['cross-fit f1']['ci95']:.3f}, "
                  f"AUC {a['cross-fit auc']['mean']:.3f}, states {a['states']['mean']:.1f} | "
                  f"hmm target only F1 {b['cross-fit f1']['mean']:.3f}", flush=True)
    if args.out:
        with open(args.out, "w") as f:
            json.dump(results, f, indent=1)


if __name__ == "__main__":
    main()
