"""The report of ``benchmarks/compare_monitoring_runs.py --gaps`` that the README quotes."""

import importlib.util
import json
from pathlib import Path

import numpy as np
import pytest

SCRIPT = Path(__file__).resolve().parents[1] / "benchmarks" / "compare_monitoring_runs.py"


@pytest.fixture(scope="module")
def compare():
    spec = importlib.util.spec_from_file_location("compare_monitoring_runs", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _write_run(directory: Path, values: dict) -> Path:
    """results.jsonl of a monitoring run: {(shape, K): (f1, best_f1, auc)} of hmm's truncation fold-model monitor."""
    directory.mkdir()
    with open(directory / "results.jsonl", "w") as f:
        for (shape, k), (f1, best, auc) in values.items():
            prefix = "truncation/nm/2d/cross-fit-folds"
            f.write(json.dumps({"key": {"shape": shape, "model": "hmm", "repeat": 0, "K": k},
                                f"{prefix}/f1": f1, f"{prefix}/best_f1": best, f"{prefix}/auc": auc}) + "\n")
        f.write(json.dumps({"key": {"shape": "a", "model": "hmm", "repeat": 0, "K": "ensemble"}, "truncation/nm/2d/cross-fit-folds/f1": 0.0}) + "\n")
    return directory


def test_gaps_are_best_minus_fitted_f1_per_unit_mean_over_k(compare, tmp_path, capsys, monkeypatch):
    monkeypatch.setattr(compare, "_oracle_of_weak_scores", lambda auc: 0.5)  # the simulation is tested below
    run = _write_run(tmp_path / "r", {("a", 3): (0.8, 0.9, 0.95), ("a", 5): (0.6, 0.9, 0.85), ("b", 3): (0.9, 0.95, 0.99)})
    compare.main([f"X={run}", "--gaps"])
    row = next(line for line in capsys.readouterr().out.splitlines() if line.startswith("| X | hmm | truncation"))
    cells = [c.strip() for c in row.strip("|").split("|")]
    gaps = [np.mean([0.1, 0.3]), 0.05]  # unit a: K=3 and K=5 averaged (the "ensemble" row is not a K); unit b
    ci = 12.706 * np.std(gaps, ddof=1) / np.sqrt(2)
    assert cells[3] == "2"
    assert cells[4] == f"{np.mean([0.7, 0.9]):.3f} ± {12.706 * np.std([0.7, 0.9], ddof=1) / np.sqrt(2):.3f}"
    assert cells[6] == f"{np.mean(gaps):.3f} ± {ci:.3f}"
    assert cells[7] == f"{np.mean([0.9, 0.99]):.3f}"


def test_the_oracle_is_optimistic_on_scores_without_signal(compare):
    chance = compare._oracle_of_weak_scores(0.5, draws=300)
    assert 0.52 < chance < 0.6  # above the 0.5 a fixed threshold would get
    assert compare._oracle_of_weak_scores(0.9, draws=300) > chance + 0.2


def test_the_model_difference_is_pooled_over_families_per_unit(compare, tmp_path, capsys):
    """cflow - hmm per (shape, repeat): mean over K, then over families; the held-out LL likewise."""
    f1 = {("hmm", "a"): {"truncation": 0.8, "detour": 0.6}, ("cflow", "a"): {"truncation": 0.9, "detour": 0.6},
          ("hmm", "b"): {"truncation": 0.7, "detour": 0.5}, ("cflow", "b"): {"truncation": 0.6, "detour": 0.9}}
    ll = {("hmm", "a"): -3.0, ("cflow", "a"): -2.5, ("hmm", "b"): -4.0, ("cflow", "b"): -4.5}
    run = tmp_path / "r"
    run.mkdir()
    with open(run / "results.jsonl", "w") as f:
        for (model, shape), by_family in f1.items():
            for k, shift in ((3, 0.05), (5, -0.05)):  # the mean over K is the value itself
                rec = {"key": {"shape": shape, "model": model, "repeat": 0, "K": k}, "test_ll_per_kf": ll[(model, shape)] + shift}
                rec.update({f"{fam}/nm/2d/cross-fit-folds/{m}": v + shift for fam, v in by_family.items() for m in ("f1", "auc")})
                f.write(json.dumps(rec) + "\n")
    compare.main([f"X={run}"])
    line = next(x for x in capsys.readouterr().out.splitlines() if "pooled over families, paired over 2 units" in x)
    pooled = [np.mean([0.1, 0.0]), np.mean([-0.1, 0.4])]
    lls = [0.5, -0.5]
    want = [f"{np.mean(v):.3f} ± {12.706 * np.std(v, ddof=1) / np.sqrt(2):.3f}" for v in (pooled, lls)]
    assert line == f"X: F1 cflow - hmm, pooled over families, paired over 2 units: {want[0]}; held-out log-likelihood per keyframe cflow - hmm: {want[1]}"


def test_the_rules_probe_scores_the_librarys_rule_as_the_experiment_does(capsys, rng):
    """benchmarks/probes/monitor_rules.py on kept features: its LR row is the experiment's fold-model monitor."""
    from cflow_jax import metrics
    from cflow_jax.experiments.monitor_eval import monitor_decisions

    spec = importlib.util.spec_from_file_location("probe_monitor_rules", SCRIPT.parent / "probes/monitor_rules.py")
    probe = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(probe)

    def feats(n, shift):
        return rng.normal(size=(n, 2)) + shift

    oof = {"pos": {3: feats(12, 1.0)}, "nm/truncation": {3: feats(12, -1.0)}}
    folds = [{"test/pos": {3: feats(20, 0.5)}, "test/nm/truncation": {3: feats(20, -0.5)}} for _ in range(2)]
    kept = {("Angle", "hmm", 0, "truncation"): dict(oof=oof, folds=folds, num_states=(3,), num_test=(20, 20), feature_set="thesis")}
    probe.report(kept)
    out = capsys.readouterr().out
    y = np.r_[np.ones(20, bool), np.zeros(20, bool)]
    tests = [np.concatenate([f["test/pos"][3], f["test/nm/truncation"][3]]) for f in folds]
    want = metrics.macro_f1(y, monitor_decisions(oof["pos"][3], oof["nm/truncation"][3], tests, "2d", 40).test >= 0)
    assert f"| LR (the library's rule) | {want:.3f} |" in out
    assert sum(line.startswith("| ") for line in out.splitlines()) == 1 + 14  # the header, then the 14 rules
    assert "- truncation:" in out


def test_the_curve_gives_f1_per_number_of_training_demos(compare, tmp_path, capsys):
    runs = {"2": {("a", 3): (0.6, 0.8, 0.7), ("a", 5): (0.8, 0.8, 0.9), ("b", 3): (0.7, 0.9, 0.8)},
            "5": {("a", 3): (0.9, 1.0, 1.0), ("b", 3): (1.0, 1.0, 1.0)}}
    dirs = {n: _write_run(tmp_path / f"n{n}", values) for n, values in runs.items()}
    plot = tmp_path / "curve.png"
    compare.main([f"{n}={d}" for n, d in dirs.items()] + ["--curve", "--plot", str(plot)])
    out = capsys.readouterr().out
    row = next(line for line in out.splitlines() if line.startswith("| hmm | truncation"))
    cells = [c.strip() for c in row.strip("|").split("|")]
    # 2 demos, values (f1, best_f1, auc): unit a averages K=3 and K=5 (F1 0.7, AUC 0.8, gap 0.1), unit b (0.7, 0.8, 0.2)
    assert cells[2] == f"{0.7:.3f} ± 0.000 ({0.8:.3f}, {np.mean([0.1, 0.2]):.3f})"
    assert cells[3].startswith(f"{0.95:.3f} ± {12.706 * np.std([0.9, 1.0], ddof=1) / np.sqrt(2):.3f} (1.000, 0.050)")
    assert "(30 + 30 test sequences)" in out and "(12 + 12 test sequences)" in out and plot.stat().st_size > 0
    with pytest.raises(SystemExit, match="number of training demos"):
        compare.main([f"A={dirs['2']}", "--curve"])
