"""Transfer with 1, 2, 3 target demonstrations (thesis chapter 4 and 5.8.4) on LASA pairs.

One unit is (pair, repeat, n): source models (Gaussian HMM and C-FlowHMM, K states) are
fitted on ``source_fraction`` of the source shape's demos; the target's 7 demos are put in a
random order, the first n train and the last ``test_demos`` test (the same test demos for
every n of a repeat). Models, each a procedure from the target training successes:

  state traversal     State Traversal Transfer of the Gaussian source (defaults of the library)
  cflow state traversal   the same of the C-FlowHMM source, through its Gaussian affine layer
  hmm fine-tuned      EM on the target from the Gaussian source
  cflow fine-tuned    EM on the target from the C-FlowHMM source
  hmm target only     a Gaussian HMM fitted on the target alone
  cflow target only   a C-FlowHMM fitted on the target alone (capacity chosen on held-out
                      demos where there are two, else its own level)
  hmm source only, cflow source only   the source models unchanged
  hmm pooled, cflow pooled   the multi-object pooling: one model fitted on the source's
                      training demos and the target's together (C-FlowHMM capacity chosen
                      by demo over both)

Monitors (2-D, logistic on ``feature_set``, by default the thesis' two features; the target's
near-misses of the family ``near_miss`` (default "truncation") as negatives), every model the
same way:
  cross-fit   the model's procedure is rerun without each fold of the target training
              successes; the classifier is trained on out-of-fold features and predicts with
              the fold models. Folds: leave one demo out for n >= 2; with one demo, 3 folds over
              its keyframe draws (every draw is a different keyframe subsampling of the same
              trajectory, so held-out draws are closer to the training ones than a new demo
              would be: every model trained on the target gets the same optimism, and the
              source-only models are unaffected).
  in-sample   the thesis: trained on the full model's features of its own training demos.
Scores: test macro-F1 and ROC AUC (successes vs near-misses of the test demos), mean and
95 % t interval over pairs x repeats; paired differences (transferred - target only, F1 and
AUC) and the best transferred row against the best target-only row. State Traversal also
reports its state count and how many keyframes opened a state.

Tuning and reporting are separate: the State Traversal defaults (covariance floor, threshold
coverage) were chosen on TUNE_PAIRS; the report pairs (``TransferProtocol.pairs``) were not
looked at. ``models`` (``--models`` on the command line) picks the table's rows.
"""

from __future__ import annotations

import dataclasses
import time
import warnings
from pathlib import Path

import jax
import numpy as np

from cflow_jax._utils.side_by_side import map_side_by_side
from cflow_jax.data.lasa import LASA_NUM_DEMOS, LasaKeyframes, lasa_keyframes, train_test_split
from cflow_jax.data.near_miss import check_family
from cflow_jax.experiments.models import model_config
from cflow_jax.experiments.monitoring import _progress
from cflow_jax.experiments.monitoring_report import interval
from cflow_jax.experiments.store import ResultStore, markdown_table, write_json
from cflow_jax.monitor.features import check_feature_set

MODELS = ("state traversal", "cflow state traversal", "hmm fine-tuned", "cflow fine-tuned", "hmm target only", "cflow target only",
          "hmm source only", "cflow source only", "hmm pooled", "cflow pooled")
MONITORS = ("cross-fit", "in-sample")
COMPARISONS = (("state traversal", "hmm target only"), ("cflow state traversal", "cflow target only"),
               ("cflow fine-tuned", "cflow target only"), ("hmm fine-tuned", "hmm target only"),
               ("hmm pooled", "hmm target only"), ("cflow pooled", "cflow target only"))
"""Paired differences the summary reports (same units, cross-fitted F1): transferred - target only."""
TUNE_PAIRS = (("Multi_Models_1", "Multi_Models_2"), ("Multi_Models_3", "Multi_Models_4"))
ONE_DEMO_FOLDS = 3


@dataclasses.dataclass(frozen=True)
class TransferProtocol:
    pairs: tuple = (("JShape", "JShape_2"), ("Leaf_1", "Leaf_2"))
    num_states: int = 5
    repeats: int = 5
    target_demos: tuple = (1, 2, 3)
    test_demos: int = 4
    source_fraction: float = 0.3
    models: tuple = MODELS
    traversal: tuple = ()  # extra keyword arguments of state_traversal_transfer, as (name, value) pairs
    near_miss: str = "truncation"  # the near-miss family of every monitor's negatives (cflow_jax.data.near_miss)
    feature_set: str = "thesis"  # the monitors' features (cflow_jax.monitor.features.FEATURE_SETS)
    seed: int = 0

    def __post_init__(self):
        for pair in self.pairs:
            if not (isinstance(pair, (tuple, list)) and len(pair) == 2):
                raise ValueError(f"every pair is (source shape, target shape), e.g. JShape:JShape_2 on the command line; got {pair!r}")
        unknown = set(self.models) - set(MODELS)
        if unknown:
            raise ValueError(f"unknown transfer models {sorted(unknown)}; choose among {MODELS}")
        check_family(self.near_miss)
        check_feature_set(self.feature_set)
        if not self.target_demos or max(self.target_demos) + self.test_demos > LASA_NUM_DEMOS or min(self.target_demos) < 1:
            raise ValueError(f"need 1 <= target demos and max(target_demos) + test_demos <= {LASA_NUM_DEMOS}; got {self.target_demos}, {self.test_demos}")


FULL_TRANSFER_PROTOCOL = TransferProtocol(pairs=TransferProtocol.pairs + TUNE_PAIRS, repeats=10)


def _subset(data: LasaKeyframes, demo_ids) -> LasaKeyframes:
    s = np.isin(data.success_ids, demo_ids)
    n = np.isin(data.near_miss_ids, demo_ids)
    return LasaKeyframes(data.success[s], data.near_miss[n], data.success_ids[s], data.near_miss_ids[n], data.shape)


def _draw_ids(ids: np.ndarray) -> np.ndarray:
    """The index of every sequence among its demo's sequences (0, 1, ... per demo)."""
    out = np.zeros(len(ids), int)
    for i in np.unique(ids):
        out[ids == i] = np.arange(np.sum(ids == i))
    return out


def _source_kind(name: str) -> str | None:
    """The source model a procedure starts from ("hmm", "cflow"), None for target-only ones."""
    if "target only" in name or name.endswith("pooled"):
        return None
    return "hmm" if name == "state traversal" else name.split()[0]


def procedures(name: str, sources: dict, protocol: TransferProtocol, key, source_demos=None):
    """(training successes Demos, their demo ids) -> model, for one of MODELS.

    sources: {"hmm" | "cflow": source model}; source_demos: (Demos, demo ids) of the source's
    training successes (the pooled models)."""
    import cflow_jax as cj

    traversal = dict(protocol.traversal)
    if name.endswith("state traversal"):
        source = sources[_source_kind(name)]
        return lambda train, ids: cj.state_traversal_transfer(source, train, key=key, **traversal)
    if name.endswith("fine-tuned"):
        return lambda train, ids: cj.fine_tune(sources[name.split()[0]], train, key=key)
    if name.endswith("source only"):
        return lambda train, ids: sources[name.split()[0]]
    kind = name.split()[0]
    cfg = model_config(kind, protocol.num_states)
    if name.endswith("pooled"):
        src, src_ids = source_demos

        def pooled(train, ids):  # target demo ids offset past the source's: every demo its own group
            groups = np.r_[np.asarray(src_ids), np.asarray(ids) + LASA_NUM_DEMOS] if cfg.chooses_capacity else None
            return cj.fit(cfg, src.concatenate(train), key=key, groups=groups)

        return pooled

    def target_only(train, ids):  # on one demo cj.fit warns: run_unit silences those warnings
        return cj.fit(cfg, train, key=key, groups=ids if cfg.chooses_capacity else None)

    return target_only


def _evaluate(procedure, train: LasaKeyframes, test: LasaKeyframes, feature_set: str) -> dict:
    """{"cross-fit": {"f1", "auc"}, "in-sample": {...}, "states": K'} of one model procedure."""
    import cflow_jax as cj
    from cflow_jax import metrics
    from cflow_jax.monitor.crossfit import assign_folds

    one_demo = np.unique(train.success_ids).size == 1
    pos_ids, neg_ids = (_draw_ids(train.success_ids), _draw_ids(train.near_miss_ids)) if one_demo else (train.success_ids, train.near_miss_ids)
    num_folds = ONE_DEMO_FOLDS if one_demo else None
    pos_fold, _ = assign_folds(pos_ids, neg_ids, num_folds)

    def fold_fitter(fold, fold_train):
        return procedure(fold_train, train.success_ids[pos_fold != fold])

    model = procedure(train.success, train.success_ids)
    y_true = np.r_[np.ones(len(test.success), bool), np.zeros(len(test.near_miss), bool)]
    out = {}
    for monitor in MONITORS:
        crossed = monitor == "cross-fit"
        mon = cj.fit_monitor(model, train.success, train.near_miss, features="2d", cross_fit=crossed, feature_set=feature_set,
                             groups=(pos_ids, neg_ids) if crossed else None, num_folds=num_folds if crossed else None,
                             fold_fitter=fold_fitter if crossed else None)
        d = np.r_[np.asarray(mon.decision_function(test.success), np.float64), np.asarray(mon.decision_function(test.near_miss), np.float64)]
        if not np.all(np.isfinite(d)):
            d = np.ones_like(d)  # a model that cannot score: every sequence a success
        out[monitor] = {"f1": metrics.macro_f1(y_true, d >= 0), "auc": metrics.roc_auc(y_true, d)}
    out["states"] = int(model.num_states)
    return out


def run_unit(source: str, target: str, repeat: int, protocol: TransferProtocol) -> dict:
    """{n: {model: {"cross-fit": {...}, "in-sample": {...}, "states": K'}}} for one (pair, repeat).

    The (n, model) cells run side by side on the CPU's cores (``map_side_by_side``: each is
    mostly compilation, which runs on one core); each cell's numbers are those of the cells
    run one after another (the same programs on the same inputs; tests/test_cli.py recomputes
    cells through the public API)."""
    import cflow_jax as cj

    key = jax.random.PRNGKey(protocol.seed * 100_003 + repeat)
    k_src, k_tgt, k_ssplit, k_order = jax.random.split(key, 4)
    src_train, _ = train_test_split(lasa_keyframes(source, k_src), k_ssplit, protocol.source_fraction)
    fit_key = jax.random.PRNGKey(repeat)
    needed = {_source_kind(name) for name in protocol.models} - {None}
    sources = {kind: cj.fit(model_config(kind, protocol.num_states), src_train.success, key=fit_key,
                            groups=src_train.success_ids if kind == "cflow" else None) for kind in sorted(needed)}
    target_data = lasa_keyframes(target, k_tgt, near_miss=protocol.near_miss)
    order = np.asarray(jax.random.permutation(k_order, LASA_NUM_DEMOS))
    test = _subset(target_data, order[LASA_NUM_DEMOS - protocol.test_demos:])

    def evaluate(job):
        n, name = job
        procedure = procedures(name, sources, protocol, fit_key, (src_train.success, src_train.success_ids))
        result = _evaluate(procedure, _subset(target_data, order[:n]), test, protocol.feature_set)
        if name.endswith("state traversal"):  # every "new" traversal event adds one state
            result["opened"] = result["states"] - int(np.sum(np.asarray(sources[_source_kind(name)].state_mask)))
        return result

    jobs = [(n, name) for n in protocol.target_demos for name in protocol.models]
    # Fits on one or two target demos warn by design; the filters are set once, in this thread,
    # around the workers (warnings.catch_warnings swaps the process' filters: not in a worker).
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", cj.FewDemonstrationsWarning)
        warnings.filterwarnings("ignore", message="capacity='auto' needs")
        results = map_side_by_side(evaluate, jobs, first_alone=False)
    out = {n: {} for n in protocol.target_demos}
    for (n, name), result in zip(jobs, results):
        out[n][name] = result
    return out


GROWS = ("pairs", "repeats")
"""Protocol fields a resumed run may change (they add units); a unit holds every model and
target-demo count of its protocol, so any other change is refused (``ResultStore``)."""


def run(protocol: TransferProtocol, out, resume: bool = False, progress: bool = True) -> dict:
    store = ResultStore(out, resume=resume, protocol=dataclasses.asdict(protocol), grows=GROWS)
    units = [(pair, r) for pair in protocol.pairs for r in range(protocol.repeats)]
    bar = _progress(len(units), progress, "transfer")
    started = time.perf_counter()
    for (source, target), repeat in units:
        unit_key = {"source": source, "target": target, "repeat": repeat, "near_miss": protocol.near_miss, "feature_set": protocol.feature_set}
        if not store.done(unit_key):
            result = run_unit(source, target, repeat, protocol)
            store.add(unit_key, {"by_n": {str(n): v for n, v in result.items()}})
        bar.update(1)
    bar.close()
    summary = summarize(store.records)
    summary["seconds"] = time.perf_counter() - started
    summary["protocol"] = dataclasses.asdict(protocol)
    write_outputs(summary, Path(out))
    return summary


def summarize(records) -> dict:
    """{"by_n": {n: {model: {metric path: interval}}}} over pairs x repeats; metric paths are
    "cross-fit f1", "cross-fit auc", "in-sample f1", "in-sample auc", "states", "opened"."""
    values: dict = {}
    for r in records:
        for n, models in r["by_n"].items():
            for name, res in models.items():
                cell = values.setdefault(n, {}).setdefault(name, {})
                for metric, v in res.items():
                    if isinstance(v, dict):
                        for score, x in v.items():
                            cell.setdefault(f"{metric} {score}", []).append(x)
                    else:
                        cell.setdefault(metric, []).append(v)
    paired, best = {"f1": {}, "auc": {}}, {}
    for n, models in values.items():
        for a, b in COMPARISONS:
            if a not in models or b not in models:
                continue
            for score in paired:
                diff = np.subtract(models[a][f"cross-fit {score}"], models[b][f"cross-fit {score}"])
                paired[score].setdefault(f"{a} - {b}", {})[n] = interval(diff)
        groups = [[m for m in models if m.endswith(("state traversal", "fine-tuned", "pooled"))], [m for m in models if m.endswith("target only")]]
        if all(groups):  # the check: the best transferred row against the best target-only row, paired
            a, b = (max(g, key=lambda m: np.mean(models[m]["cross-fit f1"])) for g in groups)
            best[n] = {"transferred": a, "target only": b, **interval(np.subtract(models[a]["cross-fit f1"], models[b]["cross-fit f1"]))}
    return {"by_n": {n: {name: {m: interval(v) for m, v in cell.items()} for name, cell in models.items()} for n, models in values.items()},
            "paired": paired["f1"], "paired_auc": paired["auc"], "best": best, "units": len(records)}


def _cell(entry: dict) -> str:
    return f"{entry['mean']:.2f}" + (f" ± {entry['ci95']:.2f}" if entry.get("ci95") is not None else "")


def tables(summary: dict) -> str:
    ns = sorted(summary["by_n"], key=int)
    names = list(summary["by_n"][ns[0]])
    parts = []
    for metric in ("cross-fit f1", "cross-fit auc", "in-sample f1", "in-sample auc"):
        rows = [[name] + [_cell(summary["by_n"][n][name][metric]) for n in ns] for name in names]
        parts += [f"## {metric}", "", markdown_table(["model"] + [f"{n} target demo{'s' * (int(n) > 1)}" for n in ns], rows), ""]
    stt = [[f"{name}: {m}"] + [_cell(summary["by_n"][n][name][m]) for n in ns] for name in names if name.endswith("state traversal") for m in ("states", "opened")]
    if stt:
        parts += ["## State Traversal", "", markdown_table([""] + [f"n={n}" for n in ns], stt), ""]
    for key, score in (("paired", "F1"), ("paired_auc", "ROC AUC")):
        paired = [[name] + [_cell(diffs[n]) if n in diffs else "" for n in ns] for name, diffs in summary.get(key, {}).items()]
        if paired:
            parts += [f"## Paired differences of cross-fit {score} (a tie where the interval holds 0)", "",
                      markdown_table(["transferred - target only"] + [f"n={n}" for n in ns], paired), ""]
    best = summary.get("best", {})
    if best:
        rows = [[f"n={n}", best[n]["transferred"], best[n]["target only"], _cell(best[n])] for n in ns if n in best]
        parts += ["## The best transferred row against the best target-only row (by mean cross-fit F1; paired F1 difference)", "",
                  markdown_table(["", "best transferred", "best target only", "difference"], rows), ""]
    return "\n".join(parts)


def write_outputs(summary: dict, out: Path) -> None:
    from cflow_jax import plots

    write_json(out / "results.json", summary)
    protocol = summary.get("protocol", {})
    negatives = f"{protocol.get('near_miss', 'truncation')} near-miss negatives, {protocol.get('feature_set', 'thesis')} features"
    header = (f"# transfer\n\nTest macro-F1 and ROC AUC (2-D monitor, {negatives}), mean ± 95 % t interval over "
              f"{summary['units']} units (pairs x repeats).\n\n")
    (out / "table.md").write_text(header + tables(summary))
    ns = sorted(summary["by_n"], key=int)
    for monitor in MONITORS:
        curves = {}
        for name in summary["by_n"][ns[0]]:
            cells = [summary["by_n"][n][name][f"{monitor} f1"] for n in ns]
            curves[name] = ([int(n) for n in ns], [c["mean"] for c in cells], [c["ci95"] or 0.0 for c in cells])
        fig = plots.f1_against_k(curves, title=f"transfer, {monitor} monitor (band: 95 % interval)")
        fig.axes[0].set_xlabel("target demonstrations")
        plots.save(fig, out / f"transfer_{monitor}.png")
