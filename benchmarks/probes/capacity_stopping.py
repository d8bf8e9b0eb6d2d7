"""Which stopping rule of the capacity search keeps the full search's choice, and at what cost?

Fits every level's folds (the full held-out curve, per sequence) on the tune shapes (LASA Angle,
GShape, JShape, Leaf_1, Worm; K = 5; 2 and 5 training demos) and on ring_banana (25 sequences,
K = 3, keys 0-2), then replays each stopping rule on the curves: the level it would choose and
how many levels it would fit. docs/flow_cost.md quotes its output.

    .venv/bin/python benchmarks/probes/capacity_stopping.py [--sets lasa rings]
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
    """(scores (L,), per-sequence held-out log-likelihoods (L, R)) with every level fitted."""
    cfg = cj.CFlowHMMConfig(num_states=num_states)
    demos = as_demos(train)
    folds = cap.demo_folds(len(demos), groups, cfg.capacity_folds)
    host = cj.Demos(x=np.asarray(demos.x), lengths=np.asarray(demos.lengths))
    levels = cap.searched_levels(cfg)
    scores, fitted, _ = cap._held_out_curve(cap.member_config(cfg), jax.random.PRNGKey(key), jax.numpy.ones(num_states, bool), host,
                                            folds, levels, cap.shared_data(demos), cap.default_strategy(), len(levels))
    return scores, np.stack([cap.held_out_per_sequence(fitted[i], folds) for i in range(len(levels))])


def replay(scores, per_sequence, worse) -> tuple[int, int]:
    """(chosen level, levels fitted) of a patience-1 search whose 'worse' test is worse(i, best)."""
    best, best_level = -np.inf, None
    for i, score in enumerate(scores):
        if score > best:
            best, best_level = score, i
        elif worse(per_sequence[i], per_sequence[best_level], score, best):
            return best_level, i + 1
    return best_level, len(scores)


RULES = {
    "first level that does not improve": lambda level, best, s, b: True,
    "first level clearly worse (default)": lambda level, best, s, b: cap.clearly_worse(level, best),
}


def cases(sets):
    if "lasa" in sets:
        for num_demos in (2, 5):
            for shape in TUNE_SHAPES:
                key = jax.random.PRNGKey(0)
                data = cj.datasets.lasa_keyframes(shape, jax.random.fold_in(key, 1))
                train, _ = cj.datasets.train_test_split(data, jax.random.fold_in(key, 2), train_fraction=num_demos / 7)
                yield f"{shape}, {num_demos} demos", (train.success, train.success_ids, 5, 0)
    if "rings" in sets:
        for seed in range(3):
            yield f"ring_banana key {seed}", (cj.datasets.ring_banana(jax.random.PRNGKey(100 + seed), 25), None, 3, seed)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sets", nargs="+", default=["lasa", "rings"], choices=["lasa", "rings"])
    args = parser.parse_args()
    totals = {name: [0, 0] for name in RULES}
    for name, (train, groups, k, key) in cases(args.sets):
        scores, per_sequence = full_curve(train, groups, k, key)
        full = int(np.argmax(scores))
        row = {"case": name, "curve": [round(float(s), 3) for s in scores], "full search": full}
        for rule, worse in RULES.items():
            chosen, fitted = replay(scores, per_sequence, worse)
            row[rule] = {"chosen": chosen, "fitted": fitted}
            totals[rule][0] += chosen == full
            totals[rule][1] += fitted
        print(json.dumps(row), flush=True)
    for rule, (same, fitted) in totals.items():
        print(f"{rule}: the full search's choice in {same} cases, {fitted} levels fitted")


if __name__ == "__main__":
    main()
