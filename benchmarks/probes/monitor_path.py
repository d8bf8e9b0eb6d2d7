"""Path-aware, calibrated and streaming monitoring on held-out LASA executions.

Not a test. For every (shape, near-miss family, repeat, model kind) unit: 2 of a shape's 7
demos train (6 keyframe draws each), the other 5 test; the model is fitted on the training
successes (flows choose their capacity on them); one cross-fitted monitor per feature set is
fitted with the training near-misses of the family as negatives (the fold models of the goal
model are shared between the sets), then scored on the test successes and near-misses:

  f1, auc         macro-F1 of predict (p_success >= 0.5) and ROC AUC of p_success
  ece             expected calibration error of p_success (10 equal-width bins), and the same
                  with a Platt intercept (``ece_intercept``) for the calibration choice
  alarm_success   share of test successes that ever raise an alarm
  alarm_early     share of test near-misses alarmed before their last keyframe
  alarm_by_end    share alarmed at or before their last keyframe
  flagged_by_end  share alarmed by the last keyframe or judged a failure there
  delay           keyframes from the first keyframe off the success path (detours: farther than
                  2 % of the shape's extent from every success of its demo) to the alarm

and the knn-dtw baseline (1-NN with dynamic time warping on the same training executions)
when ``--knn`` is given. Records go to OUT/records.jsonl (one line per unit and set); the
summary (mean and 95 % t interval over units, paired differences against the first set)
is printed and written to OUT/summary.md.

    PYTHONPATH=. .venv/bin/python benchmarks/probes/monitor_path.py --shapes BendedLine Trapezoid Worm RShape \\
        --models hmm --sets goal_dims path contrast --repeats 2 --out /tmp/path_tune
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import jax
import numpy as np

import cflow_jax as cj
from cflow_jax.data.lasa import _trajectories_cached
from cflow_jax.experiments.models import model_config
from cflow_jax.experiments.monitoring_report import interval
from cflow_jax.monitor.classifier import fit_platt, nested_decisions

FAMILIES = ("truncation", "end_offset", "detour", "time_warp")


def ece(p: np.ndarray, y: np.ndarray, bins: int = 10) -> float:
    """Expected calibration error: sum over equal-width bins of |mean p - share of successes| weighted by the bin's size."""
    idx = np.minimum((p * bins).astype(int), bins - 1)
    return float(sum(abs(p[idx == b].mean() - y[idx == b].mean()) * np.mean(idx == b) for b in range(bins) if np.any(idx == b)))


def off_path_onset(seq: np.ndarray, dense: np.ndarray, extent: float) -> int:
    """The first keyframe farther than 2 % of the extent from the dense success path (positions), or -1."""
    d = np.min(np.linalg.norm(seq[:, None, :2] - dense[None, :, :2], axis=-1), axis=1)
    off = np.flatnonzero(d > 0.02 * extent)
    return int(off[0]) if off.size else -1


def intercept_probability(mon, decisions: np.ndarray) -> np.ndarray:
    """p_success had the calibration an intercept (nested decisions of the monitor's own training rows)."""
    info = mon.info
    f, y, folds = (np.asarray(a) for a in (info.features, info.labels, info.folds))
    d = nested_decisions(f.astype(np.float64), y.astype(bool), folds, 1e-2, None, mon.kind)
    ok = np.isfinite(d)
    a, b = fit_platt(d[ok], y[ok].astype(bool), intercept=True)
    return 1.0 / (1.0 + np.exp(-(a * decisions + b)))


def evaluate(mon, test, data, family: str, dense: np.ndarray, demo_of_test_nm: np.ndarray) -> dict:
    y = np.r_[np.ones(len(test.success), bool), np.zeros(len(test.near_miss), bool)]
    demos = test.success.concatenate(test.near_miss)
    decisions = np.asarray(mon.decision_function(demos), np.float64)
    p = np.asarray(mon.probability(decisions), np.float64)
    rec = {"f1": cj.metrics.macro_f1(y, p >= 0.5), "auc": cj.metrics.roc_auc(y, p), "ece": ece(p, y),
           "ece_intercept": ece(intercept_probability(mon, decisions), y)}
    online = cj.monitor_online(mon, demos)
    first = np.asarray(online.deviation_alarm)
    lengths = np.asarray(demos.lengths)
    final_fail = ~np.asarray(online.final_success)
    s, n = y, ~y
    rec["alarm_success"] = float(np.mean(first[s] >= 0))
    rec["alarm_early"] = float(np.mean((first[n] >= 0) & (first[n] < lengths[n] - 1)))
    rec["alarm_by_end"] = float(np.mean(first[n] >= 0))
    rec["flagged_by_end"] = float(np.mean((first[n] >= 0) | final_fail[n]))
    if family == "detour":
        extent = float(np.max(np.ptp(dense[..., :2].reshape(-1, 2), axis=0)))
        delays = []
        for j, seq in enumerate(test.near_miss.to_sequences()):
            onset = off_path_onset(np.asarray(seq), dense[demo_of_test_nm[j]], extent)
            a = first[len(test.success) + j]
            if onset >= 0 and a >= 0:
                delays.append(a - onset)
        rec["delay"] = float(np.median(delays)) if delays else None
    return rec


def run_unit(shape, family, repeat, kind, sets, knn):
    key = jax.random.PRNGKey(1000 * repeat + 7)
    data = cj.datasets.lasa_keyframes(shape, key, near_miss=family)
    train, test = cj.datasets.train_test_split(data, jax.random.fold_in(key, 1))
    cfg = model_config(kind, 5)
    t0 = time.perf_counter()
    model = cj.fit(cfg, train.success, key=repeat, groups=train.success_ids if cfg.chooses_capacity else None)
    fit_seconds = time.perf_counter() - t0
    folds = {}

    def fitter(fold, positives):  # one set of fold models for every feature set
        if fold not in folds:
            folds[fold] = cj.fit(model.config, positives, key=repeat)
        return folds[fold]

    dense = _trajectories_cached(shape, "finite_difference")
    demo_of_test_nm = np.asarray(test.near_miss_ids) % 7
    out = []
    for fs in sets:
        t1 = time.perf_counter()
        mon = cj.fit_monitor(model, train.success, train.near_miss, groups=(train.success_ids, train.near_miss_ids),
                             feature_set=fs, key=repeat, fold_fitter=fitter)
        rec = evaluate(mon, test, data, family, dense, demo_of_test_nm)
        rec.update(set=fs, seconds=time.perf_counter() - t1, slope=float(mon.proba_slope))
        out.append(rec)
    if knn:
        from cflow_jax.experiments.knn_dtw import knn_dtw_decisions

        y = np.r_[np.ones(len(test.success), bool), np.zeros(len(test.near_miss), bool)]
        d = knn_dtw_decisions(train.success, train.near_miss, test.success.concatenate(test.near_miss))
        out.append({"set": "knn-dtw", "f1": cj.metrics.macro_f1(y, d >= 0), "auc": cj.metrics.roc_auc(y, d)})
    for rec in out:
        rec.update(shape=shape, family=family, repeat=repeat, model=kind, fit_seconds=fit_seconds)
    return out


def summarize(records, sets, metrics=("f1", "auc", "ece", "ece_intercept", "alarm_success", "alarm_early", "alarm_by_end",
                                      "flagged_by_end", "delay")) -> str:
    lines = []
    models = sorted({r["model"] for r in records})
    families = [f for f in FAMILIES if any(r["family"] == f for r in records)]
    names = list(sets) + (["knn-dtw"] if any(r["set"] == "knn-dtw" for r in records) else [])
    for kind in models:
        lines.append(f"\n## {kind}\n\n| family | set | " + " | ".join(metrics) + " |\n|---|---|" + "---|" * len(metrics))
        for family in families + ["pooled"]:
            for name in names:
                rows = [r for r in records if r["model"] == kind and r["set"] == name and (family == "pooled" or r["family"] == family)]
                cells = []
                for m in metrics:
                    v = [r[m] for r in rows if r.get(m) is not None]
                    if not v:
                        cells.append("-")
                        continue
                    iv = interval(v)
                    cells.append(f"{iv['mean']:.3f}" + ("" if iv["ci95"] is None else f" ± {iv['ci95']:.3f}"))
                lines.append(f"| {family} | {name} | " + " | ".join(cells) + " |")
        base = names[0]
        lines.append(f"\nPaired macro-F1 differences against {base} (per unit; 95 % t interval):\n")
        for name in names[1:]:
            for family in families + ["pooled"]:
                pairs = {}
                for r in records:
                    if r["model"] == kind and (family == "pooled" or r["family"] == family) and r["set"] in (base, name):
                        pairs.setdefault((r["shape"], r["family"], r["repeat"]), {})[r["set"]] = r["f1"]
                diff = [v[name] - v[base] for v in pairs.values() if len(v) == 2]
                if len(diff) > 1:
                    iv = interval(diff)
                    lines.append(f"- {name} - {base}, {family}: {iv['mean']:+.3f} ± {iv['ci95']:.3f} (n = {iv['n']})")
    return "\n".join(lines)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--shapes", nargs="+", required=True)
    ap.add_argument("--families", nargs="+", default=list(FAMILIES), choices=FAMILIES)
    ap.add_argument("--models", nargs="+", default=["hmm"])
    ap.add_argument("--sets", nargs="+", default=["goal_dims", "path", "contrast"])
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--knn", action="store_true", help="add the knn-dtw baseline row")
    ap.add_argument("--out", required=True)
    args = ap.parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    path = out / "records.jsonl"
    records = [json.loads(line) for line in path.read_text().splitlines()] if path.exists() else []
    done = {(r["shape"], r["family"], r["repeat"], r["model"]) for r in records}
    for shape in args.shapes:
        for family in args.families:
            for repeat in range(args.repeats):
                for kind in args.models:
                    if (shape, family, repeat, kind) in done:
                        continue
                    t = time.perf_counter()
                    new = run_unit(shape, family, repeat, kind, args.sets, args.knn)
                    with path.open("a") as f:
                        for rec in new:
                            f.write(json.dumps(rec) + "\n")
                    records += new
                    print(f"{shape} {family} r{repeat} {kind}: " + ", ".join(f"{r['set']} {r['f1']:.2f}" for r in new)
                          + f" ({time.perf_counter() - t:.0f} s)", flush=True)
    text = summarize(records, args.sets)
    (out / "summary.md").write_text(text + "\n")
    print(text)


if __name__ == "__main__":
    main()
