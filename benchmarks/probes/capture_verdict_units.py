"""Captures every monitoring column of held-out units of three protocols once, for verdict studies.

Not a test. Each unit: a goal model fitted on the training successes, one cross-fitted monitor
on every column (``feature_set="every"``: fold models, negative models, DTW references), and
stored in OUT/units.pkl: the out-of-fold training rows, labels and folds the classifier sees,
the fold-mean features of every prefix of every test execution (successes, then failures), their
lengths and labels, and the 1-NN DTW baseline's decisions on the same split.
``benchmarks/probes/verdict_rules.py`` scores decision rules on these rows in seconds.

Protocols (``--protocol``):

  lasa     a LASA shape, one near-miss family; --train-demos of the 7 demos train (the rest
           test), training and test near-misses drawn alike
  subtle   a LASA shape; the training near-misses are gross (truncation at 50-70 % of the path,
           end offsets of 15-25 %, detours of 25-40 % of the extent), the test ones subtle
           (80-93 %, 5-9 %, 8-14 %): failures nearer to the successes than any the rule saw
  arc      ``cj.datasets.arc_goal_keyframes`` (a goal that is an arc), --train-sizes training
           executions of 60, the rest test
  reach    3-D reaches over a bump (keyframes of position and velocity); --train-sizes successes
           and as many gross failures train (stops at 50-70 % of the way, detours with a big bump
           on the other side), 30 new successes and 30 subtle failures test (stops at 82-92 %,
           detours with a small bump on the other side): a new user's own data, subtler failures

    PYTHONPATH=. .venv/bin/python benchmarks/probes/capture_verdict_units.py --protocol lasa \\
        --shapes BendedLine Trapezoid --models hmm --out /tmp/verdict_tune
"""

from __future__ import annotations

import argparse
import pickle
import time
from pathlib import Path

import jax
import numpy as np

import cflow_jax as cj
from cflow_jax.data import near_miss
from cflow_jax.experiments.knn_dtw import fit_knn_dtw
from cflow_jax.experiments.models import model_config
from cflow_jax.monitor.feature_sets import feature_names

FAMILIES = ("truncation", "end_offset", "detour", "time_warp")
SUBTLE_FAMILIES = ("truncation", "end_offset", "detour")
_GROSS = {"truncation": (0.5, 0.7), "end_offset": (0.15, 0.25), "detour": (0.25, 0.4)}
_SUBTLE = {"truncation": (0.8, 0.93), "end_offset": (0.05, 0.09), "detour": (0.08, 0.14)}
_FITS: dict = {}


def _lasa(shape, family, repeat, size):
    """LASA keyframes of a family whose size range is ``size`` (a truncation's kept fraction, an
    offset's or a detour's amplitude; None: the library's)."""
    key = jax.random.PRNGKey(1000 * repeat + 7)
    kwargs = {}
    saved = near_miss.END_OFFSET_DISTANCE, near_miss.DETOUR_AMPLITUDE
    if size is not None and family == "truncation":
        kwargs["near_miss_range"] = size
    elif size is not None:
        near_miss.END_OFFSET_DISTANCE = size if family == "end_offset" else saved[0]
        near_miss.DETOUR_AMPLITUDE = size if family == "detour" else saved[1]
    try:
        return cj.datasets.lasa_keyframes(shape, key, near_miss=family, **kwargs), key
    finally:
        near_miss.END_OFFSET_DISTANCE, near_miss.DETOUR_AMPLITUDE = saved


def _reach(rng, stop=1.0, bump=0.15):
    t = int(rng.integers(6, 13))
    s = np.linspace(0.0, stop, t)
    goal, normal = np.array([0.6, 0.2, 0.4]), np.array([0.0, 0.894, -0.447])
    pts = s[:, None] * goal + bump * np.sin(np.pi * s)[:, None] * normal + rng.normal(0, 0.01, (t, 3))
    return np.concatenate([pts, np.gradient(pts, axis=0) * t / 8.0], 1)


def _reach_split(repeat, train_size):
    rng = np.random.default_rng(500 + repeat)
    half = train_size // 2
    pos = [_reach(rng) for _ in range(train_size)]
    neg = [_reach(rng, stop=rng.uniform(0.5, 0.7)) for _ in range(half)] + [_reach(rng, bump=-0.25) for _ in range(train_size - half)]
    test_pos = [_reach(rng) for _ in range(30)]
    test_neg = [_reach(rng, stop=rng.uniform(0.82, 0.92)) for _ in range(15)] + [_reach(rng, bump=-0.05) for _ in range(15)]

    def keyframes(a, b, ids_a, ids_b):
        a_d, b_d = cj.Demos.from_sequences(a, ids=ids_a), cj.Demos.from_sequences(b, ids=ids_b)
        return cj.datasets.LasaKeyframes(a_d, b_d, ids_a, ids_b, "reach")

    return (keyframes(pos, neg, np.arange(train_size), 100 + np.arange(train_size)),
            keyframes(test_pos, test_neg, np.arange(30), 100 + np.arange(30)))


def unit_split(protocol, shape, family, repeat, train_size):
    """(train, test) of a unit: the same draws and split for every model kind."""
    if protocol == "reach":
        return _reach_split(repeat, train_size)
    if protocol == "arc":
        data = cj.datasets.arc_goal_keyframes(100 + repeat, num_demos=60, sequences_per_demo=1)
        return cj.datasets.train_test_split(data, jax.random.PRNGKey(repeat), train_fraction=train_size / 60)
    fraction = (train_size - 0.25) / 7  # rounds to train_size of the 7 demos
    if protocol == "lasa":
        data, key = _lasa(shape, family, repeat, None)
        return cj.datasets.train_test_split(data, jax.random.fold_in(key, 1), train_fraction=fraction)
    gross, key = _lasa(shape, family, repeat, _GROSS[family])
    subtle, _ = _lasa(shape, family, repeat, _SUBTLE[family])
    train, _ = cj.datasets.train_test_split(gross, jax.random.fold_in(key, 1), train_fraction=fraction)
    _, test = cj.datasets.train_test_split(subtle, jax.random.fold_in(key, 1), train_fraction=fraction)
    return train, test


def _cached(key, make):
    if key not in _FITS:
        _FITS[key] = make()
    return _FITS[key]


def capture_unit(protocol, shape, family, repeat, kind, train_size, num_states) -> dict:
    train, test = unit_split(protocol, shape, family, repeat, train_size)
    cfg = model_config(kind, num_states)
    base = (protocol if protocol in ("arc", "reach") else "lasa", shape, repeat, kind, train_size, num_states)  # the successes do not depend on the family
    model = _cached(base, lambda: cj.fit(cfg, train.success, key=repeat, groups=train.success_ids if cfg.chooses_capacity else None))

    def fitter(fold, positives):
        return _cached(base + (fold,), lambda: cj.fit(model.config, positives, key=repeat))

    t = time.perf_counter()
    mon = cj.fit_monitor(model, train.success, train.near_miss, groups=(train.success_ids, train.near_miss_ids),
                         feature_set="every", key=repeat, fold_fitter=fitter)
    seconds = time.perf_counter() - t
    demos = test.success.concatenate(test.near_miss)
    online = cj.monitor_online(mon, demos)
    knn = fit_knn_dtw(train.success, train.near_miss).decision_function(demos)
    return {
        "protocol": protocol, "shape": shape, "family": family, "repeat": repeat, "model": kind, "train_size": train_size,
        "num_states": num_states, "names": feature_names("every", model.num_features), "monitor_seconds": seconds,
        "train_features": np.asarray(mon.info.features, np.float64), "train_labels": np.asarray(mon.info.labels, bool),
        "train_folds": np.asarray(mon.info.folds), "test_prefix": np.asarray(online.features, np.float64),
        "test_lengths": np.asarray(demos.lengths), "test_x": np.asarray(demos.x, np.float64),
        "test_labels": np.r_[np.ones(len(test.success), bool), np.zeros(len(test.near_miss), bool)],
        "train_x": np.asarray(train.success.concatenate(train.near_miss).x, np.float64),
        "train_lengths": np.asarray(train.success.concatenate(train.near_miss).lengths),
        "knn_decisions": knn,
    }


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--protocol", nargs="+", choices=("lasa", "subtle", "arc", "reach"), required=True,
                    help="one or more (lasa and subtle share their models within one run)")
    ap.add_argument("--shapes", nargs="+", default=["arc_goal"])
    ap.add_argument("--families", nargs="+", default=None)
    ap.add_argument("--models", nargs="+", default=["hmm"])
    ap.add_argument("--repeats", type=int, default=1)
    ap.add_argument("--first-repeat", type=int, default=0)
    ap.add_argument("--train-sizes", type=int, nargs="+", default=[2], help="training demos (lasa, subtle) or executions (arc)")
    ap.add_argument("--num-states", type=int, default=5)
    ap.add_argument("--out", required=True)
    args = ap.parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    path = out / "units.pkl"
    units = pickle.loads(path.read_bytes()) if path.exists() else []
    done = {(u["protocol"], u["shape"], u["family"], u["repeat"], u["model"], u["train_size"], u["num_states"]) for u in units}
    for shape in args.shapes:
        for repeat in range(args.first_repeat, args.first_repeat + args.repeats):
            for size in args.train_sizes:
                for kind in args.models:
                    for protocol in args.protocol:
                        families = args.families or {"lasa": FAMILIES, "subtle": SUBTLE_FAMILIES, "arc": ("off_arc",), "reach": ("subtle",)}[protocol]
                        for family in families:
                            if protocol == "subtle" and family not in SUBTLE_FAMILIES:
                                continue
                            tag = (protocol, shape, family, repeat, kind, size, args.num_states)
                            if tag in done:
                                continue
                            t = time.perf_counter()
                            units.append(capture_unit(protocol, shape, family, repeat, kind, size, args.num_states))
                            path.write_bytes(pickle.dumps(units))
                            print(f"{tag} ({time.perf_counter() - t:.0f} s)", flush=True)


if __name__ == "__main__":
    main()
