"""Paired comparison of monitoring runs that differ in one setting (e.g. the feature set).

Runs of ``cflow-jax experiment monitoring`` with the same shapes, models, K, repeats and seed
fit the same models on the same splits (every key is derived from the protocol), so their
units pair up. For each model kind and near-miss family this prints, for one monitor
variant: each run's macro-F1 (mean over K, then over units, with the 95 % t interval over
units), its ROC AUC, and the paired difference to the baseline run (mean ± 95 % t interval
over units; an interval that holds 0 is a tie), and in every run the paired difference of two
model kinds (``--models``, default cflow - hmm), and that difference pooled over families (per
unit the mean over families) beside the held-out log-likelihood per keyframe; last, each run's
difference to the baseline pooled over families and model kinds (per shape x repeat unit the
mean over families and models, then the interval over those units). With ``--per-k`` also the mean F1 at every K.
With ``--kfree`` instead: the K-free rows of every run, per model kind and family, as paired
ensemble - select and as each rule against the best single K (the K with the best mean F1 over
the units, chosen on the test labels), and ensemble - select pooled over families and runs.
With ``--gaps`` instead: the threshold gap of every run, model kind and family,
best-threshold F1 (the oracle threshold on the test decisions) - fitted F1, mean over K per
unit, with the 95 % t interval over units, and what the oracle gains on scores with no or
little signal. With ``--pair A B`` instead: the paired difference of two rows MODEL:MONITOR of every run (e.g.
``hmm:default knn-dtw:1nn-dtw``, the library's default monitor against 1-NN DTW), per family
and pooled over families. With ``--curve`` instead (runs named by their ``--train-demos``, e.g. ``2=DIR
5=DIR``): F1, AUC and threshold gap of every model kind and family against the number of
training demonstrations, and with ``--plot PATH`` its figure.

    .venv/bin/python benchmarks/compare_monitoring_runs.py thesis=results/a goal=results/b auto=results/c \
        --baseline thesis --variant cross-fit-folds
    .venv/bin/python benchmarks/compare_monitoring_runs.py A=results/a B=results/b --kfree
    .venv/bin/python benchmarks/compare_monitoring_runs.py A=results/a B=results/b --gaps
    .venv/bin/python benchmarks/compare_monitoring_runs.py demo=results/monitoring --pair hmm:default knn-dtw:1nn-dtw
    .venv/bin/python benchmarks/compare_monitoring_runs.py 2=results/n2 5=results/n5 --curve --plot demos.png
"""

from __future__ import annotations

import argparse
import json
from collections import defaultdict
from pathlib import Path

import numpy as np

from cflow_jax.experiments.monitor_eval import ROW_VARIANTS
from cflow_jax.experiments.monitoring_report import interval
from cflow_jax.monitor.feature_choice import TABLE_CANDIDATES as CANDIDATES

FAMILIES = ("truncation", "end_offset", "detour", "time_warp")


def load(directory: Path) -> list[dict]:
    with open(directory / "results.jsonl") as f:
        return [json.loads(line) for line in f if line.strip()]


def per_unit(records: list[dict], metric: str) -> dict:
    """{(model, shape, repeat): {K: value}} of one metric over the integer-K rows."""
    out: dict = defaultdict(dict)
    for r in records:
        k = r["key"]["K"]
        if isinstance(k, int) and r.get(metric) is not None:
            out[(r["key"]["model"], r["key"]["shape"], r["key"]["repeat"])][k] = r[metric]
    return out


def kfree_report(records: dict, variant: str, negatives: str) -> None:
    """Prints the K-free comparison (module docstring) of {run name: records}."""
    pooled: dict = defaultdict(list)
    print(f"K-free rows, monitor {variant}, {negatives} negatives, 2-D; intervals: 95 % t over units")
    print("\n| run | model | family | units | ensemble - select | best K | ensemble - best K | select - best K |\n|---|---|---|---|---|---|---|---|")
    for name, recs in records.items():
        rows: dict = defaultdict(dict)
        for r in recs:
            rows[(r["key"]["model"], r["key"]["shape"], r["key"]["repeat"])][r["key"]["K"]] = r
        for model in sorted({u[0] for u in rows}):
            units = [u for u in rows if u[0] == model and "ensemble" in rows[u] and "select" in rows[u]]
            for family in FAMILIES:
                metric = f"{family}/{negatives}/2d/{variant}/f1"
                if not units or metric not in rows[units[0]]["ensemble"]:
                    continue
                ks = sorted(k for k in rows[units[0]] if isinstance(k, int))
                best = max(ks, key=lambda k: np.mean([rows[u][k][metric] for u in units]))
                ens, sel, top = ([rows[u][c][metric] for u in units] for c in ("ensemble", "select", best))
                pooled[model] += list(np.subtract(ens, sel))
                print(f"| {name} | {model} | {family} | {len(units)} | {_fmt(interval(np.subtract(ens, sel)))} | {best} | "
                      f"{np.mean(ens) - np.mean(top):+.3f} | {np.mean(sel) - np.mean(top):+.3f} |")
    for model, d in pooled.items():
        print(f"\n{model}: ensemble - select pooled over families and runs ({len(d)} pairs): {_fmt(interval(d))}", end="")
    print()


def gap_report(records: dict, variant: str, negatives: str) -> None:
    """Prints the threshold gaps (module docstring) of {run name: records}."""
    print(f"threshold gap, monitor {variant}, {negatives} negatives, 2-D; intervals: 95 % t over units")
    print("\n| run | model | family | units | fitted F1 | best-threshold F1 | gap | ROC AUC |\n|---|---|---|---|---|---|---|---|")
    for name, recs in records.items():
        for family in FAMILIES:
            prefix = f"{family}/{negatives}/2d/{variant}"
            fitted, best, auc = (per_unit(recs, f"{prefix}/{m}") for m in ("f1", "best_f1", "auc"))
            for model in sorted({u[0] for u in fitted}):
                units = sorted(u for u in fitted if u[0] == model and u in best)
                f, b, a = ([np.mean(list(d[u].values())) for u in units] for d in (fitted, best, auc))
                print(f"| {name} | {model} | {family} | {len(units)} | {_fmt(interval(f))} | {_fmt(interval(b))} | "
                      f"{_fmt(interval(np.subtract(b, f)))} | {np.mean(a):.3f} |")
    for target_auc in (0.5, 0.6):
        print(f"\nthe oracle alone: Gaussian scores of AUC {target_auc} on 30 + 30 test sequences (the experiment's) give a "
              f"best-threshold macro-F1 of {_oracle_of_weak_scores(target_auc):.3f} (mean of 2000 draws)")


def curve_report(records: dict, variant: str, negatives: str, plot: str | None) -> None:
    """Prints (and with ``plot`` draws) F1 against the number of training demos: {run name = that number: records}."""
    from cflow_jax.data.lasa import LASA_NUM_DEMOS, LASA_SEQUENCES_PER_DEMO

    demos = sorted(records, key=int)
    print(f"F1 against training demos, monitor {variant}, {negatives} negatives, 2-D; mean over K per unit, 95 % t over units")
    print("\n| model | family | " + " | ".join(f"{n} demos: F1 (AUC, gap)" for n in demos) + " |\n|---|---|" + "---|" * len(demos))
    panels: dict = defaultdict(dict)
    for family in FAMILIES:
        prefix = f"{family}/{negatives}/2d/{variant}"
        by_run = {n: [per_unit(records[n], f"{prefix}/{m}") for m in ("f1", "auc", "best_f1")] for n in demos}
        for model in sorted({u[0] for n in demos for u in by_run[n][0]}):
            cells, curve = [], ([], [], [])
            for n in demos:
                f1, auc, best = ({u: np.mean(list(v.values())) for u, v in d.items() if u[0] == model} for d in by_run[n])
                if not f1:
                    cells.append("-")
                    continue
                iv = interval(list(f1.values()))
                gap = np.mean([best[u] - f1[u] for u in f1])
                cells.append(f"{_fmt(iv)} ({np.mean(list(auc.values())):.3f}, {gap:.3f})")
                for values, v in zip(curve, (int(n), iv["mean"], iv["ci95"] or 0.0)):
                    values.append(v)
            if any(c != "-" for c in cells):
                print(f"| {model} | {family} | " + " | ".join(cells) + " |")
                panels[family][model] = curve
    for n in demos:
        test_each = (LASA_NUM_DEMOS - int(n)) * LASA_SEQUENCES_PER_DEMO
        print(f"\nthe oracle alone with {n} training demos ({test_each} + {test_each} test sequences): scores of AUC 0.5 give a "
              f"best-threshold macro-F1 of {_oracle_of_weak_scores(0.5, num_each=test_each):.3f}", end="")
    print()
    if plot:
        from cflow_jax import plots

        plots.save(plots.f1_against_training_demos(panels, title=f"{variant} monitor, 95 % t intervals over units"), plot)
        print(f"figure: {plot}")


def pair_report(records: dict, a: str, b: str, negatives: str) -> None:
    """Prints, in every run, the paired macro-F1 difference of two rows MODEL:MONITOR (e.g.
    hmm:default knn-dtw:1nn-dtw) per family and pooled over families: per (shape, repeat) unit
    the mean over K of each, then the 95 % t interval over the units both ran."""
    (kind_a, variant_a), (kind_b, variant_b) = (x.split(":", 1) for x in (a, b))
    print(f"paired macro-F1 {a} - {b}, {negatives} negatives, 2-D; mean over K per unit, 95 % t over units")
    print("\n| run | family | units | " + f"{a} | {b} | difference |\n|---|---|---|---|---|---|")
    for name, recs in records.items():
        pooled: dict = defaultdict(list)
        for family in FAMILIES:
            mine_a = per_unit(recs, f"{family}/{negatives}/2d/{variant_a}/f1")
            mine_b = per_unit(recs, f"{family}/{negatives}/2d/{variant_b}/f1")
            units = sorted({u[1:] for u in mine_a if u[0] == kind_a} & {u[1:] for u in mine_b if u[0] == kind_b})
            if not units:
                continue
            va = [np.mean(list(mine_a[(kind_a, *u)].values())) for u in units]
            vb = [np.mean(list(mine_b[(kind_b, *u)].values())) for u in units]
            for u, d in zip(units, np.subtract(va, vb)):
                pooled[u].append(d)
            print(f"| {name} | {family} | {len(units)} | {_fmt(interval(va))} | {_fmt(interval(vb))} | {_fmt(interval(np.subtract(va, vb)))} |")
        if pooled:
            print(f"| {name} | pooled | {len(pooled)} | | | {_fmt(interval([np.mean(v) for v in pooled.values()]))} |")


def _oracle_of_weak_scores(target_auc: float, num_each: int = 30, draws: int = 2000) -> float:
    """Mean best-threshold macro-F1 of N(0, 1) negatives and N(delta, 1) positives, AUC = Phi(delta / sqrt 2)."""
    from scipy.stats import norm

    from cflow_jax import metrics

    rng = np.random.default_rng(0)
    y = np.r_[np.ones(num_each, bool), np.zeros(num_each, bool)]
    delta = np.sqrt(2) * norm.ppf(target_auc)
    return float(np.mean([metrics.best_threshold_macro_f1(y, rng.normal(size=2 * num_each) + delta * y) for _ in range(draws)]))


def _model_pairs(by_unit: dict, a: str, b: str) -> list:
    """The (shape, repeat) units that both model kinds ran, of a per_unit mapping."""
    return sorted({u[1:] for u in by_unit if u[0] == a} & {u[1:] for u in by_unit if u[0] == b})


def _model_difference(by_unit: dict, a: str, b: str, unit) -> float:
    """Mean over K of model kind a minus that of b, on one (shape, repeat) unit."""
    return float(np.mean(list(by_unit[(a, *unit)].values())) - np.mean(list(by_unit[(b, *unit)].values())))


def _fmt(iv: dict) -> str:
    return f"{iv['mean']:.3f}" + ("" if iv["ci95"] is None else f" ± {iv['ci95']:.3f}")


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("runs", nargs="+", help="NAME=DIRECTORY of each run")
    p.add_argument("--baseline", help="the run the others are paired against (default: the first)")
    p.add_argument("--variant", default="cross-fit-folds", choices=ROW_VARIANTS,
                   help="the monitor: 'default' is cj.fit_monitor's defaults, '1nn-dtw' the knn-dtw kind's only one")
    p.add_argument("--negatives", default="nm", choices=("nm", "reversed"))
    p.add_argument("--per-k", action="store_true", help="also the mean F1 at every K")
    p.add_argument("--kfree", action="store_true", help="the K-free rows instead: ensemble - select, and each against the best K")
    p.add_argument("--gaps", action="store_true", help="the threshold gaps instead: best-threshold F1 - fitted F1")
    p.add_argument("--curve", action="store_true",
                   help="F1 against the number of training demos instead: name each run by it (2=DIR 5=DIR)")
    p.add_argument("--plot", help="with --curve: write the figure here (PNG)")
    p.add_argument("--pair", nargs=2, metavar=("A", "B"),
                   help="the paired difference of two rows MODEL:MONITOR instead, e.g. hmm:default knn-dtw:1nn-dtw")
    p.add_argument("--models", nargs=2, metavar=("A", "B"), default=("cflow", "hmm"),
                   help="also the paired difference A - B of two model kinds in every run (default cflow hmm)")
    args = p.parse_args(argv)
    runs = dict(item.split("=", 1) for item in args.runs)
    records = {name: load(Path(d)) for name, d in runs.items()}
    if args.pair:
        pair_report(records, *args.pair, args.negatives)
        return
    if args.kfree:
        kfree_report(records, args.variant, args.negatives)
        return
    if args.gaps:
        gap_report(records, args.variant, args.negatives)
        return
    if args.curve:
        if not all(name.isdigit() for name in runs):
            raise SystemExit("--curve names each run by its number of training demos: 2=DIR 5=DIR")
        curve_report(records, args.variant, args.negatives, args.plot)
        return
    baseline = args.baseline or next(iter(runs))
    pooled: dict = defaultdict(lambda: defaultdict(list))
    by_model: dict = defaultdict(lambda: defaultdict(list))  # run -> (shape, repeat) -> A - B of each family
    print(f"monitor: {args.variant}, {args.negatives} negatives, 2-D; intervals: 95 % t over units; baseline {baseline}")
    for family in FAMILIES:
        prefix = f"{family}/{args.negatives}/2d/{args.variant}"
        f1 = {n: per_unit(r, f"{prefix}/f1") for n, r in records.items()}
        auc = {n: per_unit(r, f"{prefix}/auc") for n, r in records.items()}
        if not f1[baseline]:
            continue
        print(f"\n## {family}\n")
        print("| model | run | units | macro-F1 | ROC AUC | F1 - baseline (paired) |" + (" F1 per K |" if args.per_k else ""))
        print("|---|---|---|---|---|---|" + ("---|" if args.per_k else ""))
        for model in sorted({u[0] for u in f1[baseline]}):
            for name in runs:
                units = sorted(u for u in f1[name] if u[0] == model and u in f1[baseline])
                if not units:
                    continue
                mine = [np.mean(list(f1[name][u].values())) for u in units]
                base = [np.mean(list(f1[baseline][u].values())) for u in units]
                aucs = [np.mean(list(auc[name][u].values())) for u in units]
                diff = "-" if name == baseline else _fmt(interval(np.subtract(mine, base)))
                row = f"| {model} | {name} | {len(units)} | {_fmt(interval(mine))} | {_fmt(interval(aucs))} | {diff} |"
                if args.per_k:
                    ks = sorted({k for u in units for k in f1[name][u]})
                    row += " " + " / ".join(f"{np.mean([f1[name][u][k] for u in units if k in f1[name][u]]):.2f}" for k in ks) + " |"
                print(row)
        a, b = args.models
        for name in runs:
            pairs = _model_pairs(f1[name], a, b)
            if pairs:
                d = [_model_difference(f1[name], a, b, u) for u in pairs]
                print(f"\n{name}: F1 {a} - {b}, paired over {len(pairs)} units: {_fmt(interval(d))}", end="")
                for u, v in zip(pairs, d):
                    by_model[name][u].append(v)
        print()
        for name in runs:  # per (shape, repeat): the family's differences of every model kind, for the pooled line
            for u in f1[name]:
                if name != baseline and u in f1[baseline]:
                    pooled[name][u[1:]].append(np.mean(list(f1[name][u].values())) - np.mean(list(f1[baseline][u].values())))
        for name, recs in records.items():  # runs with feature_set "auto" record the set each monitor chose
            rows = [x for x in recs if isinstance(x["key"]["K"], int) and f"{prefix.rsplit('/', 1)[0]}/set_thesis" in x]
            if rows:
                counts = {s: int(sum(x.get(f"{prefix.rsplit('/', 1)[0]}/set_{s}", 0) for x in rows)) for s in CANDIDATES}  # older runs lack later candidates
                print(f"\n{name}: sets chosen by its {len(rows)} (unit, K) monitors: " + ", ".join(f"{s} {c}" for s, c in counts.items()))
    for name, by_unit in pooled.items():
        d = [np.mean(v) for v in by_unit.values()]
        print(f"\n{name} - {baseline}, pooled over families and models, paired over {len(d)} units: {_fmt(interval(d))}")
    for name, by_unit in by_model.items():
        d = [np.mean(v) for v in by_unit.values()]
        ll = per_unit(records[name], "test_ll_per_kf")
        line = f"\n{name}: F1 {a} - {b}, pooled over families, paired over {len(d)} units: {_fmt(interval(d))}"
        ll_pairs = _model_pairs(ll, a, b)
        if ll_pairs:
            line += f"; held-out log-likelihood per keyframe {a} - {b}: {_fmt(interval([_model_difference(ll, a, b, u) for u in ll_pairs]))}"
        print(line)


if __name__ == "__main__":
    main()
