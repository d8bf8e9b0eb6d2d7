"""Which covariance type should the Gaussian HMM use with few demonstrations?

Every unit (a shape or shape pair, and a repeat) fits one Gaussian HMM of each covariance
type ("full", "diag", "spherical", "tied"; K=5, the defaults otherwise) on 2 of 7 demos
(``--train-demos``) and scores the log-likelihood per keyframe of the held-out demos' successes. Reported:
each type's mean and its paired difference to "full" with a 95 % t interval over units (an
interval that holds 0 is a tie).

Sets (the rule "change the default to the type that wins on tune, only if it also wins
on report" was fixed before any run; nothing else is tuned):
  tune         LASA Angle, GShape, JShape, Leaf_1, Worm (D = 4: position, velocity).
  report       LASA CShape, Sine, Snake, NShape, Spoon (never looked at before the rule).
  wide-tune    a 12-D stand-in: two LASA shapes written side by side, each with position,
               velocity and acceleration (finite differences over the 1000 samples / dt),
               demo i of one shape beside demo i of the other, keyframes drawn at the same
               sample indices; pairs of the tune shapes (A, B), (B, C), ... cyclic.
  wide-report  the same from pairs of the report shapes.
  timing       log_prob of each type, D = 16, K = 9, 20 000 keyframes, against full: the
               first call (compile and run) and the median of 21 warm calls, one process.

    .venv/bin/python benchmarks/bench_covariance_types.py --set report [--repeats 3] [--train-demos 2] [--out results/covariance]
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _timing import machine_info, summary, time_call, write_json  # noqa: E402

TYPES = ("full", "diag", "spherical", "tied")
SHAPES = {
    "tune": ("Angle", "GShape", "JShape", "Leaf_1", "Worm"),
    "report": ("CShape", "Sine", "Snake", "NShape", "Spoon"),
}
NUM_STATES = 5
SEQUENCES_PER_DEMO = 6


def _per_keyframe(model, demos) -> float:
    import cflow_jax as cj

    return float(np.sum(np.asarray(cj.log_likelihood(model, demos), np.float64)) / np.sum(np.asarray(demos.lengths)))


def _fit_types(train, test, key) -> dict:
    import cflow_jax as cj

    out = {}
    for t in TYPES:
        model = cj.fit(cj.GaussianHMMConfig(num_states=NUM_STATES, covariance_type=t), train, key=key)
        out[t] = {"test": _per_keyframe(model, test), "train": _per_keyframe(model, train), "iterations": int(model.info.iterations)}
    return out


def lasa_units(shapes, repeats: int, train_demos: int) -> list[dict]:
    """D = 4 LASA keyframes, the protocol of bench_capacity.py."""
    import jax

    import cflow_jax as cj

    rows = []
    for shape in shapes:
        for repeat in range(repeats):
            key = jax.random.PRNGKey(repeat)
            data = cj.datasets.lasa_keyframes(shape, jax.random.fold_in(key, 1))
            train, test = cj.datasets.train_test_split(data, jax.random.fold_in(key, 2), train_demos / 7)
            rows.append({"case": f"{shape} r{repeat}", "dim": 4, **_fit_types(train.success, test.success, key)})
            print(_row_line(rows[-1]), flush=True)
    return rows


def wide_trajectories(shape_a: str, shape_b: str) -> np.ndarray:
    """(7, 1000, 12): [pos, vel, acc] of shape_a's demo i beside shape_b's demo i."""
    import cflow_jax as cj

    parts = []
    for shape in (shape_a, shape_b):
        traj = cj.datasets.load_lasa_trajectories(shape)  # (7, 1000, 4) pos, finite-difference vel
        dt = cj.datasets.lasa_time_steps(shape)[:, None, None]
        acc = np.gradient(traj[..., 2:], axis=1) / dt
        parts.append(np.concatenate([traj, acc], axis=-1))
    return np.concatenate(parts, axis=-1)


def draw_keyframes(trajectories: np.ndarray, demo_ids, rng) -> list[np.ndarray]:
    """SEQUENCES_PER_DEMO keyframe sequences per demo: 5-8 keyframes, first and last sample
    always, the inner ones at distinct sorted sample indices drawn uniformly (as lasa_keyframes)."""
    n = trajectories.shape[1]
    out = []
    for d in demo_ids:
        for _ in range(SEQUENCES_PER_DEMO):
            count = int(rng.integers(5, 9))
            inner = np.sort(rng.choice(np.arange(1, n - 1), size=count - 2, replace=False))
            out.append(trajectories[d, np.r_[0, inner, n - 1]])
    return out


def wide_units(shapes, repeats: int, train_demos: int) -> list[dict]:
    import jax

    import cflow_jax as cj

    rows = []
    pairs = [(shapes[i], shapes[(i + 1) % len(shapes)]) for i in range(len(shapes))]
    for a, b in pairs:
        traj = wide_trajectories(a, b)
        for repeat in range(repeats):
            rng = np.random.default_rng([repeat, len(a), len(b)])
            train_ids = rng.choice(7, size=train_demos, replace=False)
            test_ids = np.setdiff1d(np.arange(7), train_ids)
            train, test = (cj.Demos.from_sequences(draw_keyframes(traj, ids, rng)) for ids in (train_ids, test_ids))
            rows.append({"case": f"{a}+{b} r{repeat}", "dim": 12, **_fit_types(train, test, jax.random.PRNGKey(repeat))})
            print(_row_line(rows[-1]), flush=True)
    return rows


def _row_line(row: dict) -> str:
    return row["case"] + "  " + "  ".join(f"{t} {row[t]['test']:.3f}" for t in TYPES)


def summarize(rows: list[dict]) -> dict:
    from scipy.stats import t as student_t

    full = np.array([r["full"]["test"] for r in rows])
    n = len(rows)
    half = student_t.ppf(0.975, n - 1) / np.sqrt(n) if n > 1 else float("nan")
    out = {"units": n}
    for t in TYPES:
        v = np.array([r[t]["test"] for r in rows])
        d = v - full
        out[t] = {
            "mean": float(v.mean()),
            "train_mean": float(np.mean([r[t]["train"] for r in rows])),
            "minus_full_mean": float(d.mean()),
            "minus_full_95ci": float(half * d.std(ddof=1)) if n > 1 else float("nan"),
            "wins_over_full": int(np.sum(d > 0)),
        }
    return out


def run_timing(repeats: int = 7) -> dict:
    os.environ.setdefault("CFLOW_JAX_CACHE_DIR", "off")  # first calls compile (no persistent cache)
    import jax
    import jax.numpy as jnp

    from cflow_jax.emissions.gaussian import gaussian_log_prob

    k, d, n = 9, 16, 20_000
    rng = np.random.default_rng(0)
    x = jnp.asarray(rng.normal(size=(n, d)), jnp.float32)
    means = jnp.asarray(rng.normal(size=(k, d)), jnp.float32)
    trils = jnp.asarray(np.broadcast_to(np.eye(d), (k, d, d)) * 0.9, jnp.float32)
    res = {"shape": {"K": k, "D": d, "N": n}}
    jax.block_until_ready(jax.jit(lambda z: z * 2.0)(x))  # jax's own first-compile costs out of the first type's figure
    fns = {t: jax.jit(lambda m, l, z, t=t: gaussian_log_prob(m, l, z, t)) for t in TYPES}
    call = {t: (lambda t=t: jax.block_until_ready(fns[t](means, trils, x))) for t in TYPES}
    first = {t: time_call(call[t])[0] for t in TYPES}  # compile + run
    warm = {t: [] for t in TYPES}
    for _ in range(repeats):  # interleaved, so that a change of load touches every type alike
        for t in TYPES:
            warm[t].append(time_call(call[t])[0])
    for t in TYPES:
        res[t] = {"first_s": first[t], **summary(warm[t])}
    for t in TYPES[1:]:
        res[f"{t}_over_full"] = res[t]["median_s"] / res["full"]["median_s"]
        res[f"{t}_over_full_first"] = res[t]["first_s"] / res["full"]["first_s"]
    return res


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--set", choices=("tune", "report", "wide-tune", "wide-report", "timing"), default="report")
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--train-demos", type=int, default=2, choices=range(1, 7), metavar="N", help="training demos of 7 (default 2)")
    p.add_argument("--out", default=None, help="write the rows and summary as JSON here")
    args = p.parse_args(argv)
    t0 = time.perf_counter()
    if args.set == "timing":
        result = {"timing": run_timing(repeats=21)}
    else:
        shapes = SHAPES[args.set.removeprefix("wide-")]
        units = wide_units if args.set.startswith("wide") else lasa_units
        rows = units(shapes, args.repeats, args.train_demos)
        result = {"rows": rows, "summary": summarize(rows)}
    result.update(set=args.set, train_demos=args.train_demos, seconds=time.perf_counter() - t0, machine=machine_info())
    print(json.dumps(result.get("summary", result.get("timing")), indent=1))
    if args.out:
        Path(args.out).mkdir(parents=True, exist_ok=True)
        name = args.set if args.set == "timing" else f"{args.set}_{args.train_demos}demos"
        write_json(str(Path(args.out) / f"covariance_{name}.json"), result)


if __name__ == "__main__":
    main()
