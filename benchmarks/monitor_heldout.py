"""Held-out LASA monitoring check: threshold shift, feature sets, K-free monitor, online alarms.

Not a test: it fits models and prints tables (mean over shapes x repeats). The near-misses
are generated here from the LASA positions, with velocities from finite differences for
successes and near-misses alike (no stored-velocity artifact), in three families:

  truncation   the execution stops at 50-85 % of the path
  end_offset   the last 30 % bends smoothly to a point 12 % of the shape's extent beside the goal
  detour       a bump of 20 % of the extent around a random point of the middle of the path

Every unit: 2 of the 7 demos of a shape train (6 keyframe sequences each, 5-8 keyframes),
the other 5 test; near-misses of the family from the same demos. Cross-fitted monitors
(leave-one-demo-out: 2 fold models). For each monitor: the fitted-threshold macro-F1 on the
test set, the best-threshold macro-F1 of its decision values on the test set (an oracle:
the gap between the two is what a shifted threshold costs) and the ROC AUC.

    PYTHONPATH=. JAX_PLATFORMS=cpu .venv/bin/python benchmarks/monitor_heldout.py --part shift
    ... --part kfree      # monitors over K = 3..7 and the K-free monitor (Gaussian HMM)
    ... --part alarm      # online alarms: false alarms on successes, detection delay
    ... --part default --shapes CShape Sine NShape JShape Leaf_1
                          # the library's default monitor (goal_dims) against "auto" and the
                          # thesis features, library-default models (C-FlowHMM capacity="auto"),
                          # paired differences over shape x family x repeat units
    ... --part prior --shapes Sshape WShape Zshape PShape Khamesh
                          # the Gaussian HMM's covariance prior: fixed values and one chosen by
                          # leave-one-demo-out likelihood (PRIORS fixed from the CShape/Sine/NShape
                          # probe; report on shapes that probe never saw)
"""

from __future__ import annotations

import argparse
import time

import jax
import numpy as np

import cflow_jax as cj
from cflow_jax.datasets import load_lasa_trajectories
from cflow_jax.experiments.monitoring_report import interval
from cflow_jax.monitor.classifier import fit_threshold

SHAPES = ("CShape", "Sine", "NShape")
FAMILIES = ("truncation", "end_offset", "detour")
PER_DEMO = 6
MIN_KF, MAX_KF = 5, 8


def _family(pos: np.ndarray, family: str, rng) -> tuple[np.ndarray, float]:
    """A near-miss path from a (1000, 2) success path, and where (fraction of time) it departs."""
    n = len(pos)
    s = np.linspace(0.0, 1.0, n)
    extent = float(np.max(np.ptp(pos, axis=0)))
    angle = rng.uniform(0, 2 * np.pi)
    direction = np.array([np.cos(angle), np.sin(angle)])
    if family == "truncation":
        f = rng.uniform(0.5, 0.85)
        return pos[: int(round(f * n))], f
    if family == "end_offset":
        u = np.clip((s - 0.7) / 0.3, 0.0, 1.0)
        w = u * u * (3 - 2 * u)  # smoothstep: the path stops beside the goal, at rest
        return pos + 0.12 * extent * w[:, None] * direction, 0.7
    if family == "detour":
        c = rng.uniform(0.3, 0.7)
        return pos + 0.2 * extent * np.exp(-(((s - c) / 0.12) ** 2))[:, None] * direction, c - 0.15
    raise ValueError(family)


def _keyframes(path: np.ndarray, rng) -> tuple[np.ndarray, np.ndarray]:
    """(K, 4) keyframes [pos, finite-difference velocity] and their time fractions."""
    n = len(path)
    x = np.concatenate([path, np.gradient(path, axis=0) * 100.0], axis=1)
    k = int(rng.integers(MIN_KF, MAX_KF + 1))
    inner = np.sort(rng.choice(np.arange(1, n - 1), size=k - 2, replace=False))
    idx = np.concatenate([[0], inner, [n - 1]])
    return x[idx], idx / (LASA_LEN - 1)


LASA_LEN = 1000


def shape_data(shape: str, family: str, seed: int):
    """Success and near-miss sequences of every demo, with demo ids and departure indices."""
    rng = np.random.default_rng([seed, cj.datasets.LASA_SHAPES.index(shape), FAMILIES.index(family)])
    traj = load_lasa_trajectories(shape)[..., :2]
    pos, neg, ids, depart = [], [], [], []
    for d, path in enumerate(traj):
        for _ in range(PER_DEMO):
            pos.append(_keyframes(path, rng)[0])
            nm_path, departs_at = _family(path, family, rng)
            x, when = _keyframes(nm_path, rng)
            neg.append(x)
            # the first keyframe at or after the departure (truncation: the last keyframe)
            depart.append(len(x) - 1 if family == "truncation" else int(np.argmax(when >= departs_at)))
            ids.append(d)
    return pos, neg, np.array(ids), np.array(depart)


def split(seed: int, shape: str):
    perm = np.random.default_rng([seed, 99, cj.datasets.LASA_SHAPES.index(shape)]).permutation(7)
    return np.sort(perm[:2]), np.sort(perm[2:])


def unit_data(shape, family, seed):
    pos, neg, ids, depart = shape_data(shape, family, seed)
    train_ids, test_ids = split(seed, shape)
    tr = np.flatnonzero(np.isin(ids, train_ids))
    te = np.flatnonzero(np.isin(ids, test_ids))

    def demos(seqs, idx):
        return cj.Demos.from_sequences([seqs[i] for i in idx])

    def padded(seqs, idx):  # one T_max for every unit: one compiled program
        d = demos(seqs, idx)
        x = np.zeros((len(idx), MAX_KF, d.x.shape[-1]), np.float32)
        x[:, : d.x.shape[1]] = np.asarray(d.x)
        return cj.Demos(x=jax.numpy.asarray(x), lengths=d.lengths)

    return dict(
        train_pos=padded(pos, tr), train_neg=padded(neg, tr), train_ids=ids[tr],
        test_pos=padded(pos, te), test_neg=padded(neg, te), test_depart=depart[te],
    )


def scores(decision: np.ndarray, y: np.ndarray) -> dict:
    decision = np.asarray(decision, np.float64)
    fitted = cj.metrics.macro_f1(y, decision >= 0)
    best = cj.metrics.macro_f1(y, decision >= fit_threshold(decision, y))
    order = np.argsort(decision)
    ranks = np.empty(len(decision))
    ranks[order] = np.arange(1, len(decision) + 1)
    n_pos, n_neg = y.sum(), (~y).sum()
    auc = (ranks[y].sum() - n_pos * (n_pos + 1) / 2) / (n_pos * n_neg)
    return dict(f1=fitted, best=best, gap=best - fitted, auc=auc)


def configs():
    return {
        "gaussian": cj.GaussianHMMConfig(num_states=5),
        "cflow": cj.CFlowHMMConfig(num_states=5, capacity="fixed"),  # the figures in the README were measured so
    }


def _test_eval(mon, u):
    test = u["test_pos"].concatenate(u["test_neg"])
    y = np.r_[np.ones(len(u["test_pos"]), bool), np.zeros(len(u["test_neg"]), bool)]
    return scores(np.asarray(mon.decision_function(test)), y)


def units(args):
    """Every (kind, config, shape, family, seed, unit data) of the run, with a progress line per shape."""
    for kind, cfg in configs().items():
        if kind not in args.kinds:
            continue
        for shape in args.shapes:
            for family in args.families:
                for seed in range(args.repeats):
                    yield kind, cfg, shape, family, seed, unit_data(shape, family, seed)
            print(f"  {kind} {shape} done ({time.time() - START:.0f}s)", flush=True)


def part_shift(args):
    rows = []
    for kind, cfg, shape, family, seed, u in units(args):
        key = jax.random.PRNGKey(seed)
        model = cj.fit(cfg, u["train_pos"], key)
        cache = {}

        def fitter(fold, train):
            if fold not in cache:
                cache[fold] = cj.fit(cfg, train, key)
            return cache[fold]

        common = dict(groups=(u["train_ids"], u["train_ids"]), key=key, fold_fitter=fitter)
        variants = {"in-sample thesis": cj.fit_monitor(model, u["train_pos"], u["train_neg"], cross_fit=False)}
        for fs in ("thesis", "predictive"):
            for pw in ("full", "calibrated", "folds"):
                variants[f"{fs} {pw}"] = cj.fit_monitor(model, u["train_pos"], u["train_neg"], feature_set=fs, predict_with=pw, **common)
        for name, mon in variants.items():
            rows.append(dict(kind=kind, shape=shape, family=family, seed=seed, monitor=name, **_test_eval(mon, u)))
    table(rows, ("kind", "monitor"), "fitted F1, best-threshold F1, gap, AUC (mean over shapes x families x repeats)")
    table(rows, ("kind", "family", "monitor"), "per family", monitors=("in-sample thesis", "thesis full", "thesis folds", "predictive folds"))


DEFAULT_MONITORS = {"default (goal_dims)": None, "auto": "auto", "thesis": "thesis"}


def part_default(args):
    rows = []
    library = {"gaussian": cj.GaussianHMMConfig(num_states=5), "cflow": cj.CFlowHMMConfig(num_states=5)}
    for kind, _, shape, family, seed, u in units(args):
        key = jax.random.PRNGKey(seed)
        model = cj.fit(library[kind], u["train_pos"], key, groups=u["train_ids"] if kind == "cflow" else None)
        cache = {}

        def fitter(fold, train):  # the chosen capacity level refitted, as the monitor's own refits do
            if fold not in cache:
                cache[fold] = cj.fit(model.config, train, key)
            return cache[fold]

        common = dict(groups=(u["train_ids"], u["train_ids"]), key=key, fold_fitter=fitter)
        variants = {"in-sample thesis": cj.fit_monitor(model, u["train_pos"], u["train_neg"], cross_fit=False)}
        for name, fs in DEFAULT_MONITORS.items():
            variants[name] = cj.fit_monitor(model, u["train_pos"], u["train_neg"], feature_set=fs, **common)
        for name, mon in variants.items():
            rows.append(dict(kind=kind, shape=shape, family=family, seed=seed, monitor=name, **_test_eval(mon, u)))
    table(rows, ("kind", "family", "monitor"), "library-default models and monitors (fitted F1, best-threshold F1, gap, AUC)")
    by_unit = {}
    for r in rows:
        by_unit.setdefault((r["kind"], r["shape"], r["family"], r["seed"]), {})[r["monitor"]] = r
    default = "default (goal_dims)"
    for other in ("auto", "thesis", "in-sample thesis"):
        for metric in ("f1", "auc"):
            for label, family in [("pooled", None)] + [(f, f) for f in args.families]:
                diff = [v[default][metric] - v[other][metric] for k, v in by_unit.items() if family in (None, k[2])]
                _print_paired(f"default - {other} {metric} {label}", diff)
    flow, gauss = ({k[1:]: v for k, v in by_unit.items() if k[0] == kind} for kind in ("cflow", "gaussian"))
    for metric in ("f1", "auc"):
        diff = [flow[k][default][metric] - gauss[k][default][metric] for k in flow if k in gauss]
        _print_paired(f"C-FlowHMM - Gaussian HMM, default monitor, {metric}", diff)


def _print_paired(label: str, diff) -> None:
    """The mean of paired differences +- its 95 % t interval over the units."""
    iv = interval(diff)
    print(f"{label}: {iv['mean']:+.3f} +- {iv['ci95'] if iv['ci95'] is not None else float('nan'):.3f} ({iv['n']} units)")


def part_kfree(args):
    rows = []
    ks = (3, 4, 5, 6, 7)
    for kind, cfg, shape, family, seed, u in units(args):
        res = cj.sweep(cfg, u["train_pos"], num_states=ks, seeds=(seed,))
        for fs in ("thesis", "predictive"):
            kf = cj.fit_monitor(res, u["train_pos"], u["train_neg"], groups=(u["train_ids"], u["train_ids"]), feature_set=fs)
            for k in ks:
                rows.append(dict(kind=kind, features=fs, monitor=f"K={k}", **_test_eval(kf.member(k), u)))
            rows.append(dict(kind=kind, features=fs, monitor="K-free ensemble", **_test_eval(kf, u)))
            rows.append(dict(kind=kind, features=fs, monitor="K-free select", **_test_eval(kf.replace(combine="select"), u)))
    table(rows, ("kind", "features", "monitor"), "monitors over K and the K-free monitor (fitted F1 etc.)")


def part_alarm(args):
    rows = []
    for kind, cfg, shape, family, seed, u in units(args):
        key = jax.random.PRNGKey(seed)
        model = cj.fit(cfg, u["train_pos"], key)
        mon = cj.fit_monitor(model, u["train_pos"], u["train_neg"], feature_set="predictive", groups=(u["train_ids"], u["train_ids"]), key=key)
        ok = cj.monitor_online(mon, u["test_pos"])
        bad = cj.monitor_online(mon, u["test_neg"])
        depart = u["test_depart"]
        for name, field in (("deviation", "deviation_alarm"), ("settled", "settled_alarm"), ("first prefix", "first_alarm")):
            a_ok, a_bad = np.asarray(getattr(ok, field)), np.asarray(getattr(bad, field))
            fired = a_bad >= 0
            delay = (a_bad - depart)[fired]
            rows.append(dict(kind=kind, family=family, alarm=name, false_alarm=float(np.mean(a_ok >= 0)),
                             detected=float(np.mean(fired)), delay=float(np.mean(delay)) if delay.size else np.nan,
                             early=float(np.mean(delay < 0)) if delay.size else np.nan))
    table(rows, ("kind", "family", "alarm"), "online alarms: false-alarm rate on test successes, detection rate and delay (keyframes after the departure) on test near-misses")


PRIORS = (1.0, 0.3, 0.1, 0.03)


def choose_prior(cfg, train, ids, key):
    """The covariance prior with the best leave-one-demo-out log-likelihood per keyframe, and the curve."""
    curve = []
    for prior in PRIORS:
        c = cfg.replace(covariance_prior=prior)
        held = []
        for d in np.unique(ids):
            m = cj.fit(c, train[np.flatnonzero(ids != d)], key)
            test = train[np.flatnonzero(ids == d)]
            held.append(float(np.sum(np.asarray(cj.log_likelihood(m, test))) / float(np.sum(np.asarray(test.lengths)))))
        curve.append(np.mean(held))
    return PRIORS[int(np.argmax(curve))], curve


def part_prior(args):
    rows, chosen = [], []
    for kind, cfg, shape, family, seed, u in units(args):
        if kind != "gaussian":
            continue
        key = jax.random.PRNGKey(seed)
        best, _ = choose_prior(cfg, u["train_pos"], u["train_ids"], key)
        chosen.append(best)
        for name, prior in [(f"prior {p}", p) for p in PRIORS] + [("prior chosen", best)]:
            model = cj.fit(cfg.replace(covariance_prior=prior), u["train_pos"], key)
            mon = cj.fit_monitor(model, u["train_pos"], u["train_neg"], groups=(u["train_ids"], u["train_ids"]), key=key, feature_set="thesis")
            rows.append(dict(kind=kind, shape=shape, family=family, seed=seed, monitor=name, **_test_eval(mon, u)))
    table(rows, ("kind", "monitor"), "Gaussian HMM covariance prior: fold-model monitor, thesis features (mean over shapes x families x repeats)")
    table(rows, ("family", "monitor"), "per family")
    by_unit = {}
    for r in rows:
        by_unit.setdefault((r["shape"], r["family"], r["seed"]), {})[r["monitor"]] = r
    for metric in ("f1", "auc"):
        print()
        _print_paired(f"chosen - default (1.0) {metric} (95 % t)", [u["prior chosen"][metric] - u["prior 1.0"][metric] for u in by_unit.values()])
    print("chosen priors:", {p: chosen.count(p) for p in PRIORS})


def table(rows, by, title, monitors=None):
    print(f"\n## {title}\n")
    metric_keys = [k for k in rows[0] if isinstance(rows[0][k], float) and k not in by]
    groups = {}
    for r in rows:
        if monitors is not None and r["monitor"] not in monitors:
            continue
        groups.setdefault(tuple(r[b] for b in by), []).append(r)
    print("| " + " | ".join(by) + " | " + " | ".join(metric_keys) + " | n |")
    print("|" + "---|" * (len(by) + len(metric_keys) + 1))
    for key, rs in groups.items():
        vals = [np.nanmean([r[m] for r in rs]) for m in metric_keys]
        print("| " + " | ".join(map(str, key)) + " | " + " | ".join(f"{v:.3f}" for v in vals) + f" | {len(rs)} |")


if __name__ == "__main__":
    p = argparse.ArgumentParser()
    p.add_argument("--part", choices=("shift", "kfree", "alarm", "prior", "default"), required=True)
    p.add_argument("--shapes", nargs="+", default=list(SHAPES))
    p.add_argument("--families", nargs="+", default=list(FAMILIES))
    p.add_argument("--kinds", nargs="+", default=["gaussian", "cflow"])
    p.add_argument("--repeats", type=int, default=2)
    args = p.parse_args()
    START = time.time()
    {"shift": part_shift, "kfree": part_kfree, "alarm": part_alarm, "prior": part_prior, "default": part_default}[args.part](args)
    print(f"\n{time.time() - START:.0f}s")
