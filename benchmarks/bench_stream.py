"""Latency of a streaming monitor's step: one keyframe in, p_success / alarm / belief out.

Not a test. Fits a monitor (the default cross-fitted one) for a Gaussian HMM with K = 9 on
D = 16 synthetic demos, and for the default C-FlowHMM (capacity chosen on held-out demos) on a
LASA shape, then times ``stream.step`` over many keyframes (warm: after the first call, which
compiles) and the first call itself (cold, compilation included). Medians over keyframes; the
offline ``predict_proba`` of the same executions is timed beside it for scale.

    PYTHONPATH=. .venv/bin/python benchmarks/bench_stream.py [--steps 500]
"""

from __future__ import annotations

import argparse
import os
import time

import jax
import numpy as np

import cflow_jax as cj


def _gaussian_case(rng):
    d, k, per = 16, 9, 4
    means = rng.normal(size=(k, d)) * 2.0
    seqs, ids, nms = [], [], []
    for demo in range(4):
        base = means + 0.3 * rng.normal(size=(k, d))
        for _ in range(per):
            seqs.append(base + 0.2 * rng.normal(size=(k, d)))
            ids.append(demo)
            bad = base + 0.2 * rng.normal(size=(k, d))
            bad[k // 2:] += 1.5
            nms.append(bad)
    pos, neg = cj.Demos.from_sequences(seqs), cj.Demos.from_sequences(nms)
    model = cj.fit(cj.GaussianHMMConfig(num_states=k), pos, key=0)
    mon = cj.fit_monitor(model, pos, neg, groups=(np.array(ids), np.array(ids)))
    return "Gaussian HMM, K=9, D=16", mon, pos


def _cflow_case():
    data = cj.datasets.lasa_keyframes("Angle", jax.random.PRNGKey(0))
    train, test = cj.datasets.train_test_split(data, jax.random.PRNGKey(1))
    model = cj.fit(cj.CFlowHMMConfig(num_states=5), train.success, key=0, groups=train.success_ids)
    mon = cj.fit_monitor(model, train.success, train.near_miss, groups=(train.success_ids, train.near_miss_ids))
    return "C-FlowHMM (default), K=5, LASA Angle", mon, test.success


def time_stream(mon, demos, steps: int) -> dict:
    seqs = demos.to_sequences()
    stream = mon.stream()
    t = time.perf_counter()
    stream.step(seqs[0][0])
    cold = time.perf_counter() - t
    times, n = [], 0
    while n < steps:
        for seq in seqs:
            stream.reset()
            for x in seq:
                t = time.perf_counter()
                stream.step(x)
                times.append(time.perf_counter() - t)
                n += 1
    t = time.perf_counter()
    mon.predict_proba(demos)
    offline = time.perf_counter() - t
    return {"cold_s": cold, "median_ms": 1e3 * float(np.median(times)), "p90_ms": 1e3 * float(np.percentile(times, 90)),
            "offline_ms_per_keyframe": 1e3 * offline / int(np.sum(demos.lengths))}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--steps", type=int, default=500)
    ap.add_argument("--skip-cflow", action="store_true")
    args = ap.parse_args(argv)
    cases = [_gaussian_case(np.random.default_rng(0))] + ([] if args.skip_cflow else [_cflow_case()])
    print(f"load average {os.getloadavg()[0]:.1f}; {jax.devices()[0].platform}")
    print("| monitor | scoring models | first step (s, compiles) | median step (ms) | p90 (ms) | offline predict_proba (ms / keyframe) |")
    print("|---|---|---|---|---|---|")
    for name, mon, demos in cases:
        r = time_stream(mon, demos, args.steps)
        scorers = len(mon.fold_models) if mon.predict_with == "folds" else 1
        print(f"| {name} ({mon.feature_set}) | {scorers} + negatives | {r['cold_s']:.2f} | {r['median_ms']:.3f} | {r['p90_ms']:.3f} | {r['offline_ms_per_keyframe']:.3f} |")


if __name__ == "__main__":
    main()
