"""Captures every monitoring column of held-out LASA units once, for offline rule studies.

Not a test. For every (shape, family, repeat, model kind): the model on 2 training demos, one
cross-fitted "every column" monitor (fold models, negative models on the training near-misses
of the family), and stored per unit in OUT/units.pkl: the out-of-fold training features,
labels and folds the classifier would see, the fold-mean features of every prefix of every
test execution (successes, then near-misses), their lengths, and the detours' first keyframe
off the success path. ``benchmarks/probes/path_rules.py`` scores classifiers, calibrations and alarm
rules on these rows in seconds.

    PYTHONPATH=. .venv/bin/python benchmarks/probes/capture_path_features.py --shapes BendedLine Trapezoid Worm RShape \\
        --models hmm --repeats 2 --out /tmp/capture_tune
"""

from __future__ import annotations

import argparse
import pickle
import time
from pathlib import Path

import jax
import numpy as np

import cflow_jax as cj
from cflow_jax.data.lasa import _trajectories_cached
from cflow_jax.experiments.models import model_config
from cflow_jax.monitor import features as mf

FAMILIES = ("truncation", "end_offset", "detour", "time_warp")
EVERY = "every"
# every column of every set, in one set (benchmark only): "all", then what "contrast" adds
_EXTRA = [c for name in ("path", "contrast") for c in mf.FEATURE_SETS[name] if c not in mf.FEATURE_SETS["all"]]
mf.FEATURE_SETS.setdefault(EVERY, mf.FEATURE_SETS["all"] + tuple(dict.fromkeys(_EXTRA)))


def off_path_onset(seq: np.ndarray, dense: np.ndarray, extent: float) -> int:
    """The first keyframe farther than 2 % of the extent from the dense success path (positions), or -1."""
    d = np.min(np.linalg.norm(seq[:, None, :2] - dense[None, :, :2], axis=-1), axis=1)
    off = np.flatnonzero(d > 0.02 * extent)
    return int(off[0]) if off.size else -1


_FITS: dict = {}


def _cached_fit(key, make):
    """The successes of a (shape, repeat) do not depend on the family: one model (and one set of fold
    models) serves every family's unit."""
    if key not in _FITS:
        _FITS[key] = make()
    return _FITS[key]


def unit_split(shape, family, repeat):
    """(train, test) of a unit: the same draws and split for every model kind."""
    key = jax.random.PRNGKey(1000 * repeat + 7)
    data = cj.datasets.lasa_keyframes(shape, key, near_miss=family)
    return cj.datasets.train_test_split(data, jax.random.fold_in(key, 1))


def knn_decisions(train, test) -> np.ndarray:
    """The knn-dtw baseline's decisions on the unit's test executions (successes, then near-misses)."""
    from cflow_jax.experiments.knn_dtw import fit_knn_dtw

    return fit_knn_dtw(train.success, train.near_miss).decision_function(test.success.concatenate(test.near_miss))


def capture_unit(shape, family, repeat, kind) -> dict:
    train, test = unit_split(shape, family, repeat)
    cfg = model_config(kind, 5)
    model = _cached_fit((shape, repeat, kind), lambda: cj.fit(cfg, train.success, key=repeat,
                                                               groups=train.success_ids if cfg.chooses_capacity else None))

    def fitter(fold, positives):
        return _cached_fit((shape, repeat, kind, fold), lambda: cj.fit(model.config, positives, key=repeat))

    mon = cj.fit_monitor(model, train.success, train.near_miss, groups=(train.success_ids, train.near_miss_ids),
                         feature_set=EVERY, key=repeat, fold_fitter=fitter)
    demos = test.success.concatenate(test.near_miss)
    online = cj.monitor_online(mon, demos)
    dense = _trajectories_cached(shape, "finite_difference")
    extent = float(np.max(np.ptp(dense[..., :2].reshape(-1, 2), axis=0)))
    onsets = [off_path_onset(np.asarray(s), dense[i % 7], extent) for s, i in zip(test.near_miss.to_sequences(), np.asarray(test.near_miss_ids))]
    return {
        "shape": shape, "family": family, "repeat": repeat, "model": kind,
        "names": mf.feature_names(EVERY, model.num_features),
        "train_features": np.asarray(mon.info.features, np.float64), "train_labels": np.asarray(mon.info.labels, bool),
        "train_folds": np.asarray(mon.info.folds), "test_prefix": np.asarray(online.features, np.float64),
        "test_lengths": np.asarray(demos.lengths), "test_labels": np.r_[np.ones(len(test.success), bool), np.zeros(len(test.near_miss), bool)],
        "onsets": np.asarray(onsets), "knn_decisions": knn_decisions(train, test),
    }


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--shapes", nargs="+", required=True)
    ap.add_argument("--families", nargs="+", default=list(FAMILIES), choices=FAMILIES)
    ap.add_argument("--models", nargs="+", default=["hmm"])
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--out", required=True)
    args = ap.parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    path = out / "units.pkl"
    units = pickle.loads(path.read_bytes()) if path.exists() else []
    for u in units:  # units captured before the baseline was stored get it now (same split)
        if "knn_decisions" not in u:
            u["knn_decisions"] = knn_decisions(*unit_split(u["shape"], u["family"], u["repeat"]))
            path.write_bytes(pickle.dumps(units))
    done = {(u["shape"], u["family"], u["repeat"], u["model"]) for u in units}
    for shape in args.shapes:
        for repeat in range(args.repeats):
            for kind in args.models:
                for family in args.families:
                    if (shape, family, repeat, kind) in done:
                        continue
                    t = time.perf_counter()
                    units.append(capture_unit(shape, family, repeat, kind))
                    path.write_bytes(pickle.dumps(units))
                    print(f"{shape} {family} r{repeat} {kind} ({time.perf_counter() - t:.0f} s)", flush=True)


if __name__ == "__main__":
    main()
