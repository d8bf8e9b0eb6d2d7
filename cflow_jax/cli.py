"""The ``cflow-jax`` command."""

from __future__ import annotations

import argparse
import sys

import numpy as np


def _embedded_example():
    """Three-stage reach demonstrations (D = 2): a left-to-right Gaussian HMM fits them well."""
    rng = np.random.default_rng(0)
    stages = np.array([[0.0, 0.0], [1.0, 2.0], [3.0, 2.5], [4.0, 0.5]])
    seqs = []
    for _ in range(12):
        n = rng.integers(5, 9)
        t = np.linspace(0, len(stages) - 1, n)
        path = np.stack([np.interp(t, np.arange(len(stages)), stages[:, j]) for j in range(2)], 1)
        seqs.append(path + rng.normal(scale=0.15, size=path.shape))
    return seqs


def _demo(args) -> int:
    import jax

    import cflow_jax as cj

    demos = cj.Demos.from_sequences(_embedded_example())
    model = cj.fit(cj.GaussianHMMConfig(num_states=4), demos, key=jax.random.PRNGKey(0), progress=True)
    print(f"Gaussian HMM, K=4, fitted on {len(demos)} embedded demonstrations: "
          f"{int(model.info.iterations)} EM iterations, converged={bool(model.info.converged)}")
    ll = np.asarray(cj.log_likelihood(model, demos))
    rev = np.asarray(cj.log_likelihood(model, demos.reversed()))
    term = np.asarray(cj.terminal_probability(model, demos))
    print(f"{'demo':>4} {'T':>3} {'loglik/kf':>10} {'reversed/kf':>12} {'terminal':>9}")
    lengths = np.asarray(demos.lengths)
    for r in range(len(demos)):
        print(f"{r:>4} {lengths[r]:>3} {ll[r] / lengths[r]:>10.3f} {rev[r] / lengths[r]:>12.3f} {term[r]:>9.3f}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="cflow-jax", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)
    p = sub.add_parser("demo", help="fit a Gaussian HMM on an embedded example and print its scores")
    p.set_defaults(func=_demo)
    return parser


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    return args.func(args)


if __name__ == "__main__":
    sys.exit(main())
