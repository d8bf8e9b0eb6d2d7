"""Thesis 5.8.2 / 5.8.3 on LASA: monitoring of every near-miss family by every model kind.

For each shape (or pooled group of shapes), repeat and model kind: draw keyframe
demonstrations (``lasa_keyframes``: positions and finite-difference velocities) with the
near-misses of every family in ``near_miss_families`` (the successes are the same for all
families), split by demonstration (30 % train), fit one model per K on the training
successes (one ``cj.sweep`` program), and, with ``cross_fit``, one more per training demo
without it (the fold models). Monitors are fitted on the two monitoring features with
near-miss (of the same family) or reversed negatives, "2d" or "1d" features, and scored
on the test successes against the test near-misses of each family, three ways
(``monitor_eval``: in-sample, cross-fit, cross-fit-folds), at every K and K-free
(ensemble over K, K selected by its training score); beside them, with cross-fitting, the
library's default monitor on the same models (``baseline_rows``). The kinds ``knn-dtw`` and
``kernel-ridge`` are no goal models: 1-NN with DTW (``knn_dtw``) and a random-convolution-kernel
classifier (``kernel_classifier``) on the same labelled training executions, the baselines a
user would pick instead, scored on the same test sets. Every unit's numbers go to
``results.jsonl`` as it finishes; ``monitoring_report`` summarises them (mean and a 95 %
t interval over shapes and repeats), writes ``table.md``, ``results.json`` and plots.
"""

from __future__ import annotations

import dataclasses
import threading
import time
from pathlib import Path

import jax
import numpy as np

from cflow_jax._utils.side_by_side import map_side_by_side
from cflow_jax.data.lasa import LASA_NUM_DEMOS, lasa_keyframes, train_test_split
from cflow_jax.data.near_miss import NEAR_MISS_FAMILIES, check_family, check_velocity
from cflow_jax.data.split import num_train_demos
from cflow_jax.monitor.crossfit import assign_folds
from cflow_jax.monitor.feature_choice import AUTO
from cflow_jax.monitor.features import check_feature_set, needs_negative
from cflow_jax.experiments.baseline_rows import default_monitor_rows, knn_dtw_rows
from cflow_jax.experiments.models import MODEL_FREE_KINDS, check_kinds, chooses_capacity, fit_over_k
from cflow_jax.experiments.monitor_eval import K_FREE, evaluate_family
from cflow_jax.experiments.monitoring_report import shape_name, summarize, write_outputs
from cflow_jax.experiments.store import ResultStore

__all__ = [
    "FULL_PROTOCOL",
    "MULTI_OBJECT_FULL_PROTOCOL",
    "MULTI_OBJECT_PROTOCOL",
    "MonitoringProtocol",
    "run",
    "run_unit",
    "summarize",
    "train_demos",
]


@dataclasses.dataclass(frozen=True)
class MonitoringProtocol:
    """What to run. shapes: names, or tuples of names pooled as one skill (multi-object).

    The default is ``make demo``'s (about 9 minutes on 2 cores from an empty compilation cache,
    docs/baselines.md): two shapes, one of them multi-modal, 2 repeats, K in {3, 5, 7}, every
    model kind of the thesis' comparison but GenHMM-5 (the Gaussian HMM, GenHMM-2, the
    C-FlowHMM, by default choosing its capacity on held-out demos, and the thesis' C-FlowHMM,
    standard-normal base at its fixed setting), hmmlearn and the 1-NN DTW baseline, every
    near-miss family, the thesis' monitors beside the library's default one. FULL_PROTOCOL:
    11 shapes, K = 3..9, 5 repeats, GenHMM-5 too.
    velocity: "finite_difference" (default) or "stored" (LASA's stored velocity, 0 at
    every success's end). feature_set: the monitors' features (a name of
    ``cflow_jax.monitor.features.FEATURE_SETS``), or "auto": every column is computed and each
    2-D cross-fitted monitor chooses its set as ``cj.fit_monitor(feature_set="auto")`` does, on
    the out-of-fold training features; its in-sample monitor uses the same choice.
    train_fraction: the share of each shape's 7 demonstrations that train, round(0.3 * 7) = 2
    by default (the thesis' 30 %); ``train_demos(n)`` gives the fraction for n demos
    (``--train-demos`` of the CLI). 1 to 6 demos; cross-fitting needs 2.
    default_monitor: with cross_fit, also the library's default monitor (``cj.fit_monitor``
    at its defaults, on the same models and their fold models; ``baseline_rows``), the rows
    of variant "default", beside the thesis' monitors on ``feature_set``.
    """

    shapes: tuple = ("Angle", "Multi_Models_1")
    models: tuple = ("hmm", "genhmm-2", "cflow", "cflow-thesis", "hmmlearn", "knn-dtw", "kernel-ridge")
    num_states: tuple = (3, 5, 7)
    repeats: int = 2
    train_fraction: float = 0.3
    seed: int = 0
    cross_fit: bool = True
    near_miss_families: tuple = NEAR_MISS_FAMILIES
    velocity: str = "finite_difference"
    feature_set: str = "thesis"
    default_monitor: bool = True

    def __post_init__(self):
        check_kinds(self.models)
        if self.repeats < 1:
            raise ValueError("repeats must be >= 1")
        if not self.shapes or not self.num_states:
            raise ValueError("give at least one shape and one K")
        families = tuple(self.near_miss_families)
        if not families or len(set(families)) != len(families):
            raise ValueError(f"near_miss_families must name distinct families from {list(NEAR_MISS_FAMILIES)}; got {families}")
        for family in families:
            check_family(family)
        check_velocity(self.velocity)
        num_train = num_train_demos(self.train_fraction, LASA_NUM_DEMOS)
        if not 1 <= num_train < LASA_NUM_DEMOS:
            raise ValueError(f"train_fraction {self.train_fraction} trains {num_train} of the {LASA_NUM_DEMOS} demos of a shape: keep 1 to {LASA_NUM_DEMOS - 1}")
        if self.cross_fit and num_train < 2:
            raise ValueError("cross-fitting needs 2 or more training demos: raise train_fraction (e.g. train_demos(2)) or set cross_fit=False")
        if self.feature_set != AUTO:
            check_feature_set(self.feature_set)
            if needs_negative(self.feature_set):
                raise ValueError(f"feature_set {self.feature_set!r} needs a negative model per family and fold, which the experiment's "
                                 "feature tables do not fit: use the library's default monitor row, or a set of one model")


def train_demos(n: int) -> float:
    """The ``train_fraction`` that trains n of a shape's 7 demonstrations."""
    return n / LASA_NUM_DEMOS


FULL_PROTOCOL = MonitoringProtocol(
    shapes=("Angle", "CShape", "GShape", "JShape", "Leaf_1", "Sine", "Snake", "Multi_Models_1", "Multi_Models_2", "Multi_Models_3", "Multi_Models_4"),
    models=("hmm", "genhmm-2", "genhmm-5", "cflow", "cflow-thesis", "hmmlearn", "knn-dtw", "kernel-ridge"),
    num_states=tuple(range(3, 10)),
    repeats=5,
)

MULTI_OBJECT_PROTOCOL = MonitoringProtocol(shapes=(("JShape", "JShape_2"), ("Leaf_1", "Leaf_2")), models=("hmm", "cflow", "cflow-thesis", "knn-dtw"))
MULTI_OBJECT_FULL_PROTOCOL = dataclasses.replace(FULL_PROTOCOL, shapes=MULTI_OBJECT_PROTOCOL.shapes)


def _feature_sets(fitted, train_success, held_near_miss: dict, test_success, test_near_miss: dict) -> dict:
    """{name: {K: (R, 2) or None}}: "pos", "reversed", "nm/<family>", "test/pos", "test/nm/<family>"."""
    out = {"pos": fitted.features(train_success), "reversed": fitted.features(train_success.reversed())}
    for family, demos in held_near_miss.items():
        out[f"nm/{family}"] = fitted.features(demos)
    out["test/pos"] = fitted.features(test_success)
    for family, demos in test_near_miss.items():
        out[f"test/nm/{family}"] = fitted.features(demos)
    return out


def _out_of_fold(folds: list, num_states) -> dict:
    """Concatenates every fold's held-out training features: {name: {K: (R, 2) or None}}."""
    names = [n for n in folds[0] if not n.startswith("test/")]
    out = {}
    for name in names:
        out[name] = {}
        for k in num_states:
            parts = [f[name][k] for f in folds]
            out[name][k] = None if any(p is None for p in parts) else np.concatenate(parts)
    return out


def run_unit(shape, kind: str, repeat: int, protocol: MonitoringProtocol, progress: bool = False) -> dict:
    """Fits and scores one (shape, model kind, repeat). Returns {row: record}, rows = each K
    (int) and "ensemble", "select" (the K-free monitors)."""
    key = jax.random.PRNGKey(protocol.seed * 100_003 + repeat)
    k_data, k_split = jax.random.split(key)
    families = tuple(protocol.near_miss_families)
    splits = {}
    for family in families:
        data = lasa_keyframes(shape, k_data, near_miss=family, velocity=protocol.velocity)
        splits[family] = train_test_split(data, k_split, train_fraction=protocol.train_fraction)
    train, test = splits[families[0]]
    num_states = tuple(protocol.num_states)
    train_nm = {f: splits[f][0].near_miss for f in families}
    test_sets = {f: (test.success, splits[f][1].near_miss) for f in families}
    if kind in MODEL_FREE_KINDS:
        return knn_dtw_rows(train, train_nm, test_sets, num_states, kind=kind)

    t0 = time.perf_counter()
    computed = "all" if protocol.feature_set == AUTO else protocol.feature_set
    fitted = fit_over_k(kind, train.success, num_states, seed=repeat, progress=progress, groups=train.success_ids, feature_set=computed)
    fit_seconds = time.perf_counter() - t0
    test_nm = {f: splits[f][1].near_miss for f in families}
    full = _feature_sets(fitted, train.success, train_nm, test.success, test_nm)

    folds, fold_fits, oof = [], [], None
    if protocol.cross_fit:
        # The library's folds (leave-one-demo-out: one fold per training demonstration id).
        pos_fold, _ = assign_folds(train.success_ids, train.success_ids, None)
        nm_fold = {f: assign_folds(train.success_ids, splits[f][0].near_miss_ids, None)[1] for f in families}
        for fold in range(int(pos_fold.max()) + 1):
            keep = pos_fold != fold
            # Flow folds refit the capacity level the full model chose (one demo cannot choose one).
            like = fitted.models if chooses_capacity(kind) else None
            fold_fitted = fit_over_k(kind, train.success[keep], num_states, seed=repeat, like=like, feature_set=computed)
            held_nm = {f: splits[f][0].near_miss[nm_fold[f] == fold] for f in families}
            folds.append(_feature_sets(fold_fitted, train.success[~keep], held_nm, test.success, test_nm))
            fold_fits.append((train.success[keep], fold_fitted))
        oof = _out_of_fold(folds, num_states)

    records = {}
    for k in num_states:
        failed = fitted.models[k] is None
        rec = {
            "failed": failed,
            "fit_seconds": fit_seconds / len(num_states),
            "train_ll_per_kf": None if failed else float(np.mean(full["pos"][k][:, 0])),
            "test_ll_per_kf": None if failed else float(np.mean(full["test/pos"][k][:, 0])),
        }
        info = None if failed else getattr(fitted.models[k], "info", None)
        if info is not None:
            rec["iterations"] = int(info.iterations)
            rec["converged"] = bool(info.converged)
            mean_length = float(np.mean(np.asarray(train.success.lengths)))
            trace = np.asarray(info.trace, np.float64)[: rec["iterations"]] / mean_length
            rec["trace_per_kf"] = [float(v) for v in trace]
        records[k] = rec
    for row in K_FREE:
        records[row] = {"failed": bool(all(fitted.models[k] is None for k in num_states))}
    for family in families:
        num_test = (len(test.success), len(test_nm[family]))
        for row, values in evaluate_family(family, full, oof, folds, num_states, num_test, feature_set=protocol.feature_set).items():
            records[row].update(values)
    if protocol.cross_fit and protocol.default_monitor:
        nm_ids = {f: splits[f][0].near_miss_ids for f in families}
        for row, values in default_monitor_rows(kind, fitted, fold_fits, train, train_nm, nm_ids, test_sets, num_states, repeat).items():
            records[row].update(values)
    return records


GROWS = ("shapes", "models", "repeats")
"""Protocol fields a resumed run may change: they add (shape, model, repeat) units; any other
change would mix units computed under different settings (``ResultStore`` refuses it)."""


def run(protocol: MonitoringProtocol, out, resume: bool = False, progress: bool = True, name: str = "monitoring",
        side_by_side: bool = True) -> dict:
    """Runs the protocol, writing each finished unit to ``out/results.jsonl``; then the summary
    (``results.json``), a Markdown table (``table.md``) and plots. Returns the summary.
    A resumed run (``resume=True``) must keep every field outside ``GROWS``: else
    ``ProtocolMismatchError`` (a ValueError).

    side_by_side: run the model kinds on one thread per core (``map_side_by_side``), each
    kind's units in protocol order on one thread. Most of a unit is compilation, which runs on
    one core; the units' numbers are those of a run one unit at a time (the same programs on
    the same inputs; tested), and so is the summary (it reads each kind's records in order),
    but not the records' ``fit_seconds``, which are wall seconds on shared cores.
    False: one unit at a time, in protocol order (for timings).
    """
    store = ResultStore(out, resume=resume, protocol=dataclasses.asdict(protocol), grows=GROWS)
    units = [(s, m, r) for s in protocol.shapes for m in protocol.models for r in range(protocol.repeats)]
    rows = (*protocol.num_states, *K_FREE)
    bar = _progress(len(units), progress, name)
    lock = threading.Lock()  # the store and the bar, shared by the threads
    started = time.perf_counter()

    def run_units(todo):
        for shape, kind, repeat in todo:
            sname = shape_name(shape)
            unit_key = {"shape": sname, "model": kind, "repeat": repeat}
            if not all(store.done({**unit_key, "K": k}) for k in rows):
                with lock:
                    bar.set_postfix_str(f"{sname} {kind} r{repeat}")
                records = run_unit(shape, kind, repeat, protocol)
                with lock:
                    for k, rec in records.items():
                        store.add({**unit_key, "K": k}, rec)
            with lock:
                bar.update(1)

    if side_by_side:
        map_side_by_side(run_units, [[u for u in units if u[1] == kind] for kind in protocol.models], first_alone=False)
    else:
        run_units(units)
    bar.close()
    summary = summarize(store.records, protocol)
    summary["seconds"] = time.perf_counter() - started
    summary["protocol"] = dataclasses.asdict(protocol)
    write_outputs(summary, Path(out), title=name)
    return summary


class _NoBar:
    def update(self, n=1):
        pass

    def set_postfix_str(self, s):
        pass

    def close(self):
        pass


def _progress(total, enabled, desc):
    if not enabled:
        return _NoBar()
    from tqdm.auto import tqdm

    return tqdm(total=total, desc=desc)
