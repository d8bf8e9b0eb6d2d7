"""Which stopping rule of the capacity search keeps the full search's choice, and at what cost?

Fits every level's folds (the full held-out curve, per sequence) on the tune shapes (LASA Angle,
GShape, JShape, Leaf_1, Worm; K = 5; 2 and 5 training demos), on ring_banana (25 sequences,
K = 3, keys 0-2) and optionally on three skills of benchmarks/bench_realistic.py ("stacked": 30
sequences of 12-D, K = 5), then replays each stopping rule on the curves: the level it would
choose, how many levels and fold fits it would cost. docs/flow_cost.md quotes its output.

    .venv/bin/python benchmarks/probes/capacity_stopping.py [--sets lasa rings stacked]
"""

from __future__ import annotations

import argparse
import json

import jax
import numpy as np

import cflow_jax as cj
from cflow_jax.data.validation import as_demos
from cflow_jax.fitting import capacity as cap

TUNE_SHAPES = ("Angle", "GShape", "JShape", "Leaf_1", "Worm")


def full_curve(train, groups, num_states: int, key: int):
    """(scores (L,), per-sequence held-out log-likelihoods (L, R), folds (R,), demo index (R,)) with every
    level fitted."""
    cfg = cj.CFlowHMMConfig(num_states=num_states)
    demos = as_demos(train)
    folds = cap.demo_folds(len(demos), groups, cfg.capacity_folds)
    host = cj.Demos(x=np.asarray(demos.x), lengths=np.asarray(demos.lengths))
    levels = cap.searched_levels(cfg)
    scores, fitted, _, _ = cap._held_out_curve(cap.member_config(cfg), jax.random.PRNGKey(key), jax.numpy.ones(num_states, bool), host,
                                               folds, levels, cap.shared_data(demos), cap.default_strategy(), len(levels),
                                               race=False)
    return scores, np.stack([cap.held_out_per_sequence(fitted[i], folds) for i in range(len(levels))]), folds, cap.demo_index(len(demos), groups)


def replay(scores, per_sequence, folds, demo_of, worse, race: bool = False) -> tuple[int, int, int]:
    """(chosen level, levels fitted, fold fits) of a patience-1 search whose 'worse' test is
    worse(level, best, score, best score); race: a level after the first is first tested on its
    first RACE_FOLDS folds (capacity_stop.raced_out), its other folds fitted only if it passes."""
    num_folds = int(folds.max()) + 1
    best, best_level, fold_fits = -np.inf, None, 0
    racing = cap.can_race(folds, demo_of)
    for i, score in enumerate(scores):
        if race and best_level is not None and racing:
            fold_fits += cap.RACE_FOLDS
            level = np.where(folds < cap.RACE_FOLDS, per_sequence[i], np.nan)
            if cap.raced_out(level, per_sequence[best_level], folds, demo_of, cap.RACE_FOLDS):
                return best_level, i + 1, fold_fits
            fold_fits += num_folds - cap.RACE_FOLDS
        else:
            fold_fits += num_folds
        if score > best:
            best, best_level = score, i
        elif worse(per_sequence[i], per_sequence[best_level], score, best):
            return best_level, i + 1, fold_fits
    return best_level, len(scores), fold_fits


RULES = {  # name: (worse test, raced)
    "first level that does not improve": (lambda level, best, s, b: True, False),
    "first level clearly worse": (lambda level, best, s, b: cap.clearly_worse(level, best), False),
    "first level clearly worse, raced on 2 folds of >= 6 demos (default)": (lambda level, best, s, b: cap.clearly_worse(level, best), True),
}


def cases(sets):
    if "lasa" in sets:
        for num_demos in (2, 5):
            for shape in TUNE_SHAPES:
                key = jax.random.PRNGKey(0)
                data = cj.datasets.lasa_keyframes(shape, jax.random.fold_in(key, 1))
                train, _ = cj.datasets.train_test_split(data, jax.random.fold_in(key, 2), train_fraction=num_demos / 7)
                yield f"{shape}, {num_demos} demos", (train.success, train.success_ids, 5, 0)
    if "stacked" in sets:  # benchmarks/bench_realistic.py's skills: 30 sequences of 12-D, each its own demo
        import sys
        from pathlib import Path
        sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
        import bench_realistic

        train, _ = bench_realistic.data(3, 30)
        for skill in range(3):
            yield f"stacked LASA skill {skill}, 30 sequences", (train[skill], None, 5, 0)
    if "rings" in sets:
        for seed in range(3):
            yield f"ring_banana key {seed}", (cj.datasets.ring_banana(jax.random.PRNGKey(100 + seed), 25), None, 3, seed)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sets", nargs="+", default=["lasa", "rings"], choices=["lasa", "rings", "stacked"])
    parser.add_argument("--curves", default=None, help="also write every case's curves (per sequence, folds) to this .npz")
    args = parser.parse_args()
    totals = {name: [0, 0, 0] for name in RULES}
    curves = {}
    for name, (train, groups, k, key) in cases(args.sets):
        scores, per_sequence, folds, demo_of = full_curve(train, groups, k, key)
        curves[f"{name}|scores"], curves[f"{name}|per_sequence"], curves[f"{name}|folds"] = scores, per_sequence, folds
        curves[f"{name}|demo_of"] = demo_of
        if args.curves:
            np.savez(args.curves, **curves)
        full = int(np.argmax(scores))
        row = {"case": name, "curve": [round(float(s), 3) for s in scores], "full search": full, "folds": int(folds.max()) + 1}
        for rule, (worse, race) in RULES.items():
            chosen, fitted, fold_fits = replay(scores, per_sequence, folds, demo_of, worse, race)
            row[rule] = {"chosen": chosen, "fitted": fitted, "fold fits": fold_fits}
            totals[rule][0] += chosen == full
            totals[rule][1] += fitted
            totals[rule][2] += fold_fits
        print(json.dumps(row), flush=True)
    for rule, (same, fitted, fold_fits) in totals.items():
        print(f"{rule}: the full search's choice in {same} cases, {fitted} levels and {fold_fits} fold fits")


if __name__ == "__main__":
    main()
