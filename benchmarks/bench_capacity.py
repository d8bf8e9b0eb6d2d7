"""Does the chosen capacity earn its keep on held-out data? And what does the choice cost?

Every case fits, on the same training demos, a Gaussian HMM, the C-FlowHMM at the one
fixed setting used before capacity was chosen (capacity="fixed": noise 0.1, scale bound 1),
and the C-FlowHMM with capacity="auto" (levels chosen by held-out demos inside the training
set). Score: log-likelihood per keyframe of data none of them saw.

Sets (the levels were set before looking at "report" and "rings"):
  tune    LASA Angle, GShape, JShape, Leaf_1, Worm: 2 of 7 demos train (successes), the
          other 5 test, K=5, 2 repeats: the set used to look at the levels.
  report  LASA CShape, Sine, Snake, NShape, Spoon, same protocol (never tuned on).
  rings   ring/banana toy data (``cj.datasets.ring_banana``): 25 training sequences, 300
          test sequences, K=3, 2 keys; the exact density gives the ceiling.
  timing  fresh-process first call and warm second call of cj.fit, capacity auto vs fixed
          (LASA CShape, K=5).

    .venv/bin/python benchmarks/bench_capacity.py --set report [--out results/capacity]
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _timing import emit, machine_info, spawn_self, write_json  # noqa: E402

SETS = {
    "tune": ("Angle", "GShape", "JShape", "Leaf_1", "Worm"),
    "report": ("CShape", "Sine", "Snake", "NShape", "Spoon"),
}


def _per_keyframe(model, demos) -> float:
    import cflow_jax as cj

    return float(np.sum(np.asarray(cj.log_likelihood(model, demos), np.float64)) / np.sum(np.asarray(demos.lengths)))


def _fit_all(train, test, num_states: int, key, groups=None) -> dict:
    import jax

    import cflow_jax as cj

    out = {}
    configs = {
        "gaussian": cj.GaussianHMMConfig(num_states=num_states),
        "cflow-fixed": cj.CFlowHMMConfig(num_states=num_states, capacity="fixed"),
        "cflow-auto": cj.CFlowHMMConfig(num_states=num_states),
    }
    for name, cfg in configs.items():
        t0 = time.perf_counter()
        model = cj.fit(cfg, train, key=key, groups=groups if name == "cflow-auto" else None)
        jax.block_until_ready(model)
        seconds = time.perf_counter() - t0
        out[name] = {"test": _per_keyframe(model, test), "train": _per_keyframe(model, train), "seconds": seconds}
        if name == "cflow-auto":
            sel = model.info.capacity
            out[name]["chosen"] = int(sel.chosen)
            out[name]["held_out_curve"] = [float(v) for v in np.asarray(sel.held_out)]
    return out


def run_lasa(shapes, repeats: int = 2, num_states: int = 5) -> list[dict]:
    import jax

    import cflow_jax as cj

    rows = []
    for shape in shapes:
        for repeat in range(repeats):
            key = jax.random.PRNGKey(repeat)
            data = cj.datasets.lasa_keyframes(shape, jax.random.fold_in(key, 1))
            train, test = cj.datasets.train_test_split(data, jax.random.fold_in(key, 2))
            res = _fit_all(train.success, test.success, num_states, key, groups=train.success_ids)
            rows.append({"case": f"{shape} r{repeat}", **res})
            print(_row_line(rows[-1]), flush=True)
    return rows


def run_rings(keys=(0, 1), num_train: int = 25, num_test: int = 300) -> list[dict]:
    import jax

    import cflow_jax as cj

    rows = []
    for k in keys:
        train = cj.datasets.ring_banana(jax.random.PRNGKey(100 + k), num_train)
        test = cj.datasets.ring_banana(jax.random.PRNGKey(200 + k), num_test)
        res = _fit_all(train, test, 3, jax.random.PRNGKey(k))
        truth = cj.datasets.ring_banana_log_likelihood(test)
        res["truth"] = {"test": float(truth.sum() / np.asarray(test.lengths).sum())}
        rows.append({"case": f"rings key {k}", **res})
        print(_row_line(rows[-1]), flush=True)
    return rows


def _row_line(row: dict) -> str:
    parts = [row["case"]] + [f"{m} {row[m]['test']:.3f}" for m in ("gaussian", "cflow-fixed", "cflow-auto", "truth") if m in row]
    return "  ".join(parts) + f"  (level {row['cflow-auto']['chosen']})"


def summarize(rows: list[dict]) -> dict:
    g = np.array([r["gaussian"]["test"] for r in rows])
    out = {"cases": len(rows)}
    for m in ("cflow-fixed", "cflow-auto"):
        v = np.array([r[m]["test"] for r in rows])
        d = v - g
        out[m] = {
            "mean": float(v.mean()),
            "minus_gaussian_mean": float(d.mean()),
            "minus_gaussian_95ci": float(1.96 * d.std(ddof=1) / np.sqrt(len(d))) if len(d) > 1 else float("nan"),
            "worse_by_0.1": int(np.sum(d < -0.1)),
            "seconds_median": float(np.median([r[m]["seconds"] for r in rows])),
        }
    out["gaussian"] = {"mean": float(g.mean()), "seconds_median": float(np.median([r["gaussian"]["seconds"] for r in rows]))}
    out["chosen_levels"] = [r["cflow-auto"]["chosen"] for r in rows]
    return out


def worker(capacity: str) -> None:
    """Fresh process: first and second cj.fit on LASA CShape (K=5)."""
    import jax

    import cflow_jax as cj

    data = cj.datasets.lasa_keyframes("CShape", jax.random.PRNGKey(1))
    train, _ = cj.datasets.train_test_split(data, jax.random.PRNGKey(2))
    cfg = cj.CFlowHMMConfig(num_states=5, capacity=capacity)
    times = []
    for i in range(2):
        t0 = time.perf_counter()
        m = cj.fit(cfg, train.success, key=jax.random.PRNGKey(i), groups=train.success_ids if capacity == "auto" else None)
        jax.block_until_ready(m.log_initial)
        times.append(time.perf_counter() - t0)
    emit({"capacity": capacity, "first": times[0], "second": times[1]})


def run_timing(repeats: int = 3) -> dict:
    env = {"CFLOW_JAX_CACHE_DIR": "off", "JAX_PLATFORMS": "cpu"}
    res = {}
    for capacity in ("fixed", "auto"):
        runs = [spawn_self(__file__, ["--capacity", capacity], timeout=1800, env=env) for _ in range(repeats)]
        res[capacity] = {k: float(np.median([r[k] for r in runs])) for k in ("first", "second")}
    res["ratio_first"] = res["auto"]["first"] / res["fixed"]["first"]
    res["ratio_second"] = res["auto"]["second"] / res["fixed"]["second"]
    return res


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--set", choices=("tune", "report", "rings", "timing"), default="report")
    p.add_argument("--repeats", type=int, default=2)
    p.add_argument("--out", default=None, help="write the rows and summary as JSON here")
    p.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    p.add_argument("--capacity", default="auto", help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.worker:
        return worker(args.capacity)
    t0 = time.perf_counter()
    if args.set == "timing":
        result = {"timing": run_timing(args.repeats)}
    else:
        rows = run_lasa(SETS[args.set], args.repeats) if args.set in SETS else run_rings(tuple(range(args.repeats)))
        result = {"rows": rows, "summary": summarize(rows)}
    result.update(set=args.set, seconds=time.perf_counter() - t0, machine=machine_info())
    print(json.dumps(result.get("summary", result.get("timing")), indent=1))
    if args.out:
        Path(args.out).mkdir(parents=True, exist_ok=True)
        write_json(str(Path(args.out) / f"capacity_{args.set}.json"), result)


if __name__ == "__main__":
    main()
