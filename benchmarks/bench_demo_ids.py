"""Held-out density with and without the demonstration ids: one LASA unit per shape.

    .venv/bin/python benchmarks/bench_demo_ids.py [SHAPE ...]   (default Angle Multi_Models_1)

For each shape: lasa_keyframes (key 0), train_test_split (key 1: 2 of 7 demos train), then the
Gaussian HMM, the default C-FlowHMM on Demos that carry their ids (its capacity search holds
out whole demonstrations) and the same C-FlowHMM on the Demos with the ids dropped (every
keyframe draw held out alone), K=5, key 0. Prints the test successes' log-likelihood per
keyframe, the capacity search's folds and the fit call's wall time (fresh process: it includes
compilation).
"""

from __future__ import annotations

import os
import sys
import time

import jax
import numpy as np

import cflow_jax as cj


def unit(shape: str) -> None:
    data = cj.datasets.lasa_keyframes(shape, jax.random.PRNGKey(0))
    train, test = cj.datasets.train_test_split(data, jax.random.PRNGKey(1))
    keyframes = float(np.sum(np.asarray(test.success.lengths)))
    variants = (
        ("Gaussian HMM", cj.GaussianHMMConfig(num_states=5), train.success),
        ("C-FlowHMM, ids carried", cj.CFlowHMMConfig(num_states=5), train.success),
        ("C-FlowHMM, ids dropped", cj.CFlowHMMConfig(num_states=5), train.success.with_ids(None)),
    )
    for name, cfg, demos in variants:
        start = time.perf_counter()
        model = cj.fit(cfg, demos, key=0)
        model.log_initial.block_until_ready()
        seconds = time.perf_counter() - start
        held_out = float(np.sum(np.asarray(cj.log_likelihood(model, test.success)))) / keyframes
        folds = "-" if model.info.capacity is None else model.info.capacity.num_folds
        print(f"| {shape} | {name} | {held_out:.2f} | {folds} | {seconds:.1f} |", flush=True)


def main(argv=None) -> int:
    shapes = (argv if argv is not None else sys.argv[1:]) or ["Angle", "Multi_Models_1"]
    print("| shape | model | held-out loglik / keyframe | capacity folds | fit s |\n|---|---|---|---|---|")
    for shape in shapes:
        unit(shape)
    print(f"load average {os.getloadavg()[0]:.1f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
