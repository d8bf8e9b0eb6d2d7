"""Thesis 5.8.2 / 5.8.3 on LASA: monitoring macro-F1 of every model kind against K.

For each shape (or pooled group of shapes), repeat and model kind: draw keyframe
demonstrations (``lasa_keyframes``), split by demonstration (30 % train), fit one model
per K on the training successes (one ``cj.sweep`` program), compute the monitoring
features and fit monitors four ways: negatives = near-miss (NM) or reversed training
demos, x features "1d" or "2d"; each in-sample (the thesis) and cross-fitted
(out-of-fold features from models refitted without each training demo). The test score
is the macro-F1 of test successes against test near-misses.
"""

from __future__ import annotations

import dataclasses
import time
from pathlib import Path
from typing import Sequence

import jax
import numpy as np

from cflow_jax import metrics
from cflow_jax.data.lasa import lasa_keyframes, train_test_split
from cflow_jax.experiments.models import check_kinds, fit_over_k
from cflow_jax.experiments.store import ResultStore, markdown_table, write_json
from cflow_jax.monitor import fit_monitor_from_features

NEGATIVES = ("nm", "reversed")
FEATURES = ("2d", "1d")
FITS = ("in-sample", "cross-fit")


@dataclasses.dataclass(frozen=True)
class MonitoringProtocol:
    """What to run. shapes: names, or tuples of names pooled as one skill (multi-object).

    The default is sized for ``make demo`` (about 10 minutes on 2 cores): two shapes, one of
    them multi-modal, 2 repeats, K in {3, 5, 7, 9}, GenHMM-5 left to ``--full``
    (FULL_PROTOCOL: 11 shapes, K = 3..9, 5 repeats, every model kind).
    """

    shapes: tuple = ("Angle", "Multi_Models_1")
    models: tuple = ("hmm", "genhmm-2", "cflow", "hmmlearn")
    num_states: tuple = (3, 5, 7, 9)
    repeats: int = 2
    train_fraction: float = 0.3
    seed: int = 0
    cross_fit: bool = True

    def __post_init__(self):
        check_kinds(self.models)
        if self.repeats < 1:
            raise ValueError("repeats must be >= 1")
        if not self.shapes or not self.num_states:
            raise ValueError("give at least one shape and one K")


FULL_PROTOCOL = MonitoringProtocol(
    shapes=("Angle", "CShape", "GShape", "JShape", "Leaf_1", "Sine", "Snake", "Multi_Models_1", "Multi_Models_2", "Multi_Models_3", "Multi_Models_4"),
    models=("hmm", "genhmm-2", "genhmm-5", "cflow", "hmmlearn"),
    num_states=tuple(range(3, 10)),
    repeats=5,
)

MULTI_OBJECT_PROTOCOL = MonitoringProtocol(shapes=(("JShape", "JShape_2"), ("Leaf_1", "Leaf_2")))
MULTI_OBJECT_FULL_PROTOCOL = dataclasses.replace(FULL_PROTOCOL, shapes=MULTI_OBJECT_PROTOCOL.shapes)


def shape_name(shape) -> str:
    return shape if isinstance(shape, str) else "+".join(shape)


def _score(pos_f, neg_f, test_pos_f, test_neg_f, kind: str, num_test: tuple[int, int]) -> float:
    """Test macro-F1 of a monitor fitted on (pos_f, neg_f).

    A model that failed to fit (features None or not finite) counts as a monitor that
    calls everything a success.
    """
    y_true = np.r_[np.ones(num_test[0]), np.zeros(num_test[1])].astype(bool)
    arrays = (pos_f, neg_f, test_pos_f, test_neg_f)
    if any(a is None or not np.all(np.isfinite(a)) for a in arrays):
        return float(metrics.macro_f1(y_true, np.ones_like(y_true)))
    mon = fit_monitor_from_features(pos_f, neg_f, features=kind)
    y_pred = np.asarray(mon.decide(np.concatenate([test_pos_f, test_neg_f]))) >= 0
    return float(metrics.macro_f1(y_true, y_pred))


def run_unit(shape, kind: str, repeat: int, protocol: MonitoringProtocol, progress: bool = False) -> dict:
    """Fits and scores one (shape, model kind, repeat) over every K. Returns {K: record}."""
    key = jax.random.PRNGKey(protocol.seed * 100_003 + repeat)
    k_data, k_split = jax.random.split(key)
    data = lasa_keyframes(shape, k_data)
    train, test = train_test_split(data, k_split, train_fraction=protocol.train_fraction)
    t0 = time.perf_counter()
    fitted = fit_over_k(kind, train.success, protocol.num_states, seed=repeat, progress=progress)
    models = fitted.models
    fit_seconds = time.perf_counter() - t0

    in_sample = {
        "pos": fitted.features(train.success),
        "nm": fitted.features(train.near_miss),
        "reversed": fitted.features(train.success.reversed()),
    }
    test_pos = fitted.features(test.success)
    test_neg = fitted.features(test.near_miss)

    cross = None
    if protocol.cross_fit:
        cross = {"pos": {}, "nm": {}, "reversed": {}}
        ids = np.unique(train.success_ids)
        parts = {k: {"pos": [], "nm": [], "reversed": []} for k in protocol.num_states}
        for fold in ids:
            keep = train.success_ids != fold
            fold_fitted = fit_over_k(kind, train.success[keep], protocol.num_states, seed=repeat)
            held_pos = train.success[~keep]
            held_nm = train.near_miss[train.near_miss_ids == fold]
            for name, demos in (("pos", held_pos), ("nm", held_nm), ("reversed", held_pos.reversed())):
                for k, f in fold_fitted.features(demos).items():
                    parts[k][name].append(f)
        for k in protocol.num_states:
            for name in ("pos", "nm", "reversed"):
                fs = parts[k][name]
                cross[name][k] = None if any(f is None for f in fs) else np.concatenate(fs)

    records = {}
    for k in protocol.num_states:
        failed = models[k] is None
        rec = {
            "failed": failed,
            "fit_seconds": fit_seconds / len(protocol.num_states),
            "train_ll_per_kf": None if failed else float(np.mean(in_sample["pos"][k][:, 0])),
            "test_ll_per_kf": None if failed else float(np.mean(test_pos[k][:, 0])),
        }
        info = None if failed else getattr(models[k], "info", None)
        if info is not None:
            rec["iterations"] = int(info.iterations)
            rec["converged"] = bool(info.converged)
            mean_length = float(np.mean(np.asarray(train.success.lengths)))
            trace = np.asarray(info.trace, np.float64)[: rec["iterations"]] / mean_length
            rec["trace_per_kf"] = [float(v) for v in trace]
        num_test = (len(test.success), len(test.near_miss))
        for neg in NEGATIVES:
            for feat in FEATURES:
                rec[f"f1/{neg}/{feat}/in-sample"] = _score(in_sample["pos"][k], in_sample[neg][k], test_pos[k], test_neg[k], feat, num_test)
                if cross is not None:
                    rec[f"f1/{neg}/{feat}/cross-fit"] = _score(cross["pos"][k], cross[neg][k], test_pos[k], test_neg[k], feat, num_test)
        records[k] = rec
    return records


def run(protocol: MonitoringProtocol, out, resume: bool = False, progress: bool = True, name: str = "monitoring") -> dict:
    """Runs the protocol, writing each finished unit to ``out/results.jsonl``; then the summary
    (``results.json``), a Markdown table (``table.md``) and plots. Returns the summary."""
    store = ResultStore(out, resume=resume)
    units = [(s, m, r) for s in protocol.shapes for m in protocol.models for r in range(protocol.repeats)]
    bar = _progress(len(units), progress, name)
    started = time.perf_counter()
    for shape, kind, repeat in units:
        sname = shape_name(shape)
        unit_key = {"shape": sname, "model": kind, "repeat": repeat}
        if all(store.done({**unit_key, "K": k}) for k in protocol.num_states):
            bar.update(1)
            continue
        if bar is not None:
            bar.set_postfix_str(f"{sname} {kind} r{repeat}")
        for k, rec in run_unit(shape, kind, repeat, protocol).items():
            store.add({**unit_key, "K": k}, rec)
        bar.update(1)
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


def summarize(records: Sequence[dict], protocol: MonitoringProtocol) -> dict:
    """Mean and std of every metric per (model, K), over shapes and repeats."""
    out = {"models": {}}
    shapes = {shape_name(s) for s in protocol.shapes}
    for kind in protocol.models:
        per_k = {}
        for k in protocol.num_states:
            rows = [r for r in records if r["key"]["model"] == kind and r["key"]["K"] == k and r["key"]["shape"] in shapes]
            if not rows:
                continue
            entry = {"n": len(rows), "failed": int(sum(r["failed"] for r in rows))}
            for metric in rows[0]:
                if metric.startswith("f1/") or metric.endswith("_ll_per_kf") or metric == "iterations":
                    vals = np.array([r[metric] for r in rows if r.get(metric) is not None], float)
                    if vals.size:
                        entry[metric] = {"mean": float(vals.mean()), "std": float(vals.std())}
            conv = [r["converged"] for r in rows if "converged" in r]
            if conv:
                entry["stopped_on_criterion"] = int(sum(conv))
                entry["stopped_on_cap"] = int(len(conv) - sum(conv))
            per_k[str(k)] = entry
        out["models"][kind] = per_k
    return out


def f1_table(summary: dict, metric: str) -> str:
    """Rows: model kinds; columns: mean macro-F1 per K and over all K."""
    models = summary["models"]
    ks = sorted({int(k) for per_k in models.values() for k in per_k})
    rows = []
    for kind, per_k in models.items():
        vals = [per_k.get(str(k), {}).get(metric, {}).get("mean", float("nan")) for k in ks]
        stds = [per_k.get(str(k), {}).get(metric, {}).get("std", float("nan")) for k in ks]
        row = [kind] + [f"{v:.2f} ± {s:.2f}" for v, s in zip(vals, stds)] + [float(np.nanmean(vals))]
        rows.append(row)
    return markdown_table(["model"] + [f"K={k}" for k in ks] + ["mean"], rows)


def overview_table(summary: dict) -> str:
    """Rows: model kinds; columns: mean macro-F1 over K for every monitor variant."""
    variants = [f"f1/{n}/{f}/{m}" for n in NEGATIVES for f in FEATURES for m in FITS]
    present = [v for v in variants if any(v in e for per_k in summary["models"].values() for e in per_k.values())]
    rows = []
    for kind, per_k in summary["models"].items():
        row = [kind]
        for v in present:
            vals = [e[v]["mean"] for e in per_k.values() if v in e]
            row.append(float(np.mean(vals)) if vals else float("nan"))
        fails = sum(e.get("failed", 0) for e in per_k.values())
        n = sum(e.get("n", 0) for e in per_k.values())
        row.append(f"{fails}/{n}")
        rows.append(row)
    header = ["model"] + [v[3:].replace("/", " ") for v in present] + ["failed fits"]
    return markdown_table(header, rows)


DEFAULT_METRIC = "f1/nm/2d/in-sample"


def write_outputs(summary: dict, out: Path, title: str) -> None:
    from cflow_jax import plots

    write_json(out / "results.json", summary)
    parts = [f"# {title}", "", "Mean test macro-F1 over shapes and repeats (± std).", ""]
    for metric in ("f1/nm/2d/in-sample", "f1/nm/2d/cross-fit", "f1/reversed/2d/in-sample"):
        if any(metric in e for per_k in summary["models"].values() for e in per_k.values()):
            parts += [f"## {metric[3:].replace('/', ', ')}", "", f1_table(summary, metric), ""]
    parts += ["## every monitor variant (mean over K)", "", overview_table(summary), ""]
    (out / "table.md").write_text("\n".join(parts))
    for metric in ("f1/nm/2d/in-sample", "f1/nm/2d/cross-fit", "f1/reversed/2d/in-sample"):
        curves = {}
        for kind, per_k in summary["models"].items():
            ks = sorted(int(k) for k in per_k if metric in per_k[k])
            if ks:
                curves[kind] = (ks, [per_k[str(k)][metric]["mean"] for k in ks], [per_k[str(k)][metric]["std"] for k in ks])
        if curves:
            fig = plots.f1_against_k(curves, title=f"{title}: {metric[3:].replace('/', ', ')}")
            plots.save(fig, out / f"f1_vs_k_{metric[3:].replace('/', '_')}.png")
    write_trace_plot(out, title)


def write_trace_plot(out: Path, title: str) -> None:
    """Training log-likelihood per keyframe against EM iteration for the first unit of every
    model kind at its middle K (thesis figure 5.9), from ``results.jsonl``."""
    import json

    from cflow_jax import plots

    traces = {}
    with open(out / "results.jsonl") as f:
        records = [json.loads(line) for line in f if line.strip()]
    by_model: dict = {}
    for r in records:
        if "trace_per_kf" in r:
            by_model.setdefault(r["key"]["model"], []).append(r)
    for kind, rows in by_model.items():
        first = [r for r in rows if r["key"]["shape"] == rows[0]["key"]["shape"] and r["key"]["repeat"] == rows[0]["key"]["repeat"]]
        ks = sorted(r["key"]["K"] for r in first)
        mid = ks[len(ks) // 2]
        row = next(r for r in first if r["key"]["K"] == mid)
        traces[f"{kind} (K={mid}, {row['key']['shape']}, {'criterion' if row['converged'] else 'cap'} at {row['iterations']})"] = row["trace_per_kf"]
    if traces:
        fig = plots.log_likelihood_traces(traces, title=f"{title}: EM traces (training successes)")
        plots.save(fig, out / "em_traces.png")
