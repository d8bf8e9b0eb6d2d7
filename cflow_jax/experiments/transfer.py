"""Thesis 5.8.4 (fine-tune transfer of a C-FlowHMM) and chapter 4 (State Traversal
iterations) on LASA pairs of similar shapes.

Fine-tune: a C-FlowHMM fitted on 30 % of a source shape's demos is fine-tuned on 15 % of
the target's (1 of 7 demos); it is compared with a Gaussian HMM and a C-FlowHMM trained on
that 15 % alone. State Traversal: a Gaussian HMM of the source is transferred to the
target with 1, 2, ... target demos (thesis Algorithm 1) and compared with a Gaussian HMM
fitted on those demos alone. Every monitor is "2d" with near-miss negatives of the
target's training demos; the score is test macro-F1 (target successes vs near-misses).
"""

from __future__ import annotations

import dataclasses
import time
from pathlib import Path

import jax
import numpy as np

from cflow_jax import metrics
from cflow_jax.data.lasa import LASA_NUM_DEMOS, LasaKeyframes, lasa_keyframes, train_test_split
from cflow_jax.experiments.models import fit_over_k, model_config
from cflow_jax.experiments.monitoring import _progress
from cflow_jax.experiments.store import ResultStore, markdown_table, write_json
from cflow_jax.monitor import fit_monitor_from_features, monitor_features


@dataclasses.dataclass(frozen=True)
class TransferProtocol:
    pairs: tuple = (("JShape", "JShape_2"), ("Leaf_1", "Leaf_2"))
    num_states: tuple = (3, 5, 7)
    repeats: int = 3
    source_fraction: float = 0.3
    target_fraction: float = 0.15
    traversal_steps: int = 4  # State Traversal iterations: 1..steps target demos
    traversal_states: int = 5
    seed: int = 0


FULL_TRANSFER_PROTOCOL = TransferProtocol(
    pairs=(("JShape", "JShape_2"), ("Leaf_1", "Leaf_2"), ("Multi_Models_1", "Multi_Models_2"), ("Multi_Models_3", "Multi_Models_4")),
    num_states=tuple(range(3, 10)),
    repeats=5,
    traversal_steps=5,
)


def _f1(model, train: LasaKeyframes, test: LasaKeyframes) -> float:
    """Test macro-F1 of a 2-D monitor fitted on the training successes vs near-misses."""
    y_true = np.r_[np.ones(len(test.success)), np.zeros(len(test.near_miss))].astype(bool)
    if model is None:
        return float(metrics.macro_f1(y_true, np.ones_like(y_true)))
    pos, neg = (np.asarray(monitor_features(model, d), np.float64) for d in (train.success, train.near_miss))
    test_f = np.concatenate([np.asarray(monitor_features(model, d), np.float64) for d in (test.success, test.near_miss)])
    if not all(np.all(np.isfinite(a)) for a in (pos, neg, test_f)):
        return float(metrics.macro_f1(y_true, np.ones_like(y_true)))
    mon = fit_monitor_from_features(pos, neg, features="2d")
    return float(metrics.macro_f1(y_true, np.asarray(mon.decide(test_f)) >= 0))


def _subset(data: LasaKeyframes, demo_ids) -> LasaKeyframes:
    s = np.isin(data.success_ids, demo_ids)
    n = np.isin(data.near_miss_ids, demo_ids)
    return LasaKeyframes(data.success[s], data.near_miss[n], data.success_ids[s], data.near_miss_ids[n], data.shape)


def fine_tune_unit(source: str, target: str, repeat: int, protocol: TransferProtocol) -> dict:
    """{K: {model name: F1}} for one (pair, repeat)."""
    import cflow_jax as cj

    key = jax.random.PRNGKey(protocol.seed * 100_003 + repeat)
    k_src, k_tgt, k_ssplit, k_tsplit = jax.random.split(key, 4)
    src_train, _ = train_test_split(lasa_keyframes(source, k_src), k_ssplit, protocol.source_fraction)
    tgt_train, tgt_test = train_test_split(lasa_keyframes(target, k_tgt), k_tsplit, protocol.target_fraction)
    source_flows = fit_over_k("cflow", src_train.success, protocol.num_states, seed=repeat, groups=src_train.success_ids).models
    target_flows = fit_over_k("cflow", tgt_train.success, protocol.num_states, seed=repeat, groups=tgt_train.success_ids).models
    target_hmms = fit_over_k("hmm", tgt_train.success, protocol.num_states, seed=repeat).models
    out = {}
    for k in protocol.num_states:
        tuned = cj.fine_tune(source_flows[k], tgt_train.success, key=jax.random.PRNGKey(repeat))
        out[k] = {
            "cflow fine-tuned": _f1(tuned, tgt_train, tgt_test),
            "cflow target only": _f1(target_flows[k], tgt_train, tgt_test),
            "hmm target only": _f1(target_hmms[k], tgt_train, tgt_test),
            "cflow source only": _f1(source_flows[k], tgt_train, tgt_test),
        }
    return out


def traversal_unit(source: str, target: str, repeat: int, protocol: TransferProtocol) -> dict:
    """{number of target demos: {"state traversal": F1, "hmm target only": F1}}."""
    import cflow_jax as cj

    key = jax.random.PRNGKey(protocol.seed * 100_003 + repeat)
    k_src, k_tgt, k_ssplit, k_order = jax.random.split(key, 4)
    src_train, _ = train_test_split(lasa_keyframes(source, k_src), k_ssplit, protocol.source_fraction)
    target_data = lasa_keyframes(target, k_tgt)
    cfg = model_config("hmm", protocol.traversal_states)
    source_hmm = cj.fit(cfg, src_train.success, key=jax.random.PRNGKey(repeat))
    order = np.asarray(jax.random.permutation(k_order, LASA_NUM_DEMOS))
    out = {}
    for n in range(1, protocol.traversal_steps + 1):
        train, test = _subset(target_data, order[:n]), _subset(target_data, order[n:])
        transferred = cj.state_traversal_transfer(source_hmm, train.success, key=jax.random.PRNGKey(repeat))
        baseline = cj.fit(cfg, train.success, key=jax.random.PRNGKey(repeat))
        out[n] = {
            "state traversal": _f1(transferred, train, test),
            "hmm target only": _f1(baseline, train, test),
            "transferred states": int(transferred.num_states),
        }
    return out


def run(protocol: TransferProtocol, out, resume: bool = False, progress: bool = True) -> dict:
    store = ResultStore(out, resume=resume)
    units = [(kind, pair, r) for kind in ("fine-tune", "traversal") for pair in protocol.pairs for r in range(protocol.repeats)]
    bar = _progress(len(units), progress, "transfer")
    started = time.perf_counter()
    for kind, (source, target), repeat in units:
        unit_key = {"experiment": kind, "source": source, "target": target, "repeat": repeat}
        if store.done(unit_key):
            bar.update(1)
            continue
        fn = fine_tune_unit if kind == "fine-tune" else traversal_unit
        result = fn(source, target, repeat, protocol)
        store.add(unit_key, {"by_step": {str(k): v for k, v in result.items()}})
        bar.update(1)
    bar.close()
    summary = summarize(store.records)
    summary["seconds"] = time.perf_counter() - started
    summary["protocol"] = dataclasses.asdict(protocol)
    write_outputs(summary, Path(out))
    return summary


def summarize(records) -> dict:
    """{experiment: {step: {model: {mean, std}}}} over pairs and repeats."""
    out: dict = {}
    for r in records:
        exp = out.setdefault(r["key"]["experiment"], {})
        for step, values in r["by_step"].items():
            for name, v in values.items():
                exp.setdefault(step, {}).setdefault(name, []).append(v)
    return {
        exp: {step: {name: {"mean": float(np.mean(v)), "std": float(np.std(v))} for name, v in models.items()} for step, models in steps.items()}
        for exp, steps in out.items()
    }


def tables(summary: dict) -> str:
    parts = []
    for exp, label in (("fine-tune", "K"), ("traversal", "target demos")):
        if exp not in summary:
            continue
        steps = sorted(summary[exp], key=int)
        names = [n for n in summary[exp][steps[0]] if n != "transferred states"]
        rows = [[name] + [f"{summary[exp][s][name]['mean']:.2f} ± {summary[exp][s][name]['std']:.2f}" for s in steps] for name in names]
        if exp == "traversal":
            rows.append(["states after traversal"] + [f"{summary[exp][s]['transferred states']['mean']:.1f}" for s in steps])
        parts += [f"## {exp}", "", markdown_table(["model"] + [f"{label}={s}" for s in steps], rows), ""]
    return "\n".join(parts)


def write_outputs(summary: dict, out: Path) -> None:
    from cflow_jax import plots

    write_json(out / "results.json", summary)
    (out / "table.md").write_text("# transfer\n\nMean test macro-F1 (2-D monitor, near-miss negatives).\n\n" + tables(summary))
    for exp, label in (("fine-tune", "K"), ("traversal", "target demos")):
        if exp not in summary:
            continue
        steps = sorted(summary[exp], key=int)
        names = [n for n in summary[exp][steps[0]] if n != "transferred states"]
        curves = {n: ([int(s) for s in steps], [summary[exp][s][n]["mean"] for s in steps], [summary[exp][s][n]["std"] for s in steps]) for n in names}
        fig = plots.f1_against_k(curves, title=f"transfer: {exp}")
        fig.axes[0].set_xlabel(label)
        plots.save(fig, out / f"transfer_{exp}.png")
