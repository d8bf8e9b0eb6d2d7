"""Every CLI command on a tiny configuration, end to end."""

import json

import numpy as np
import pytest

import cflow_jax as cj
from cflow_jax.cli import main


@pytest.fixture
def demo_files(tmp_path, rng):
    def seqs(n, reverse=False):
        out = []
        for _ in range(n):
            t = np.linspace(0, 1, rng.integers(5, 8))[:, None]
            x = np.hstack([t, t ** 2]) + rng.normal(scale=0.05, size=(len(t), 2))
            out.append(x[::-1] if reverse else x)
        return out

    pos = cj.Demos.from_sequences(seqs(10))
    neg = cj.Demos.from_sequences(seqs(10, reverse=True))
    cj.save_npz(pos, tmp_path / "pos.npz")
    cj.save_npz(neg, tmp_path / "neg.npz")
    test = pos.concatenate(neg)
    cj.save_csv(test, tmp_path / "test.csv", labels=np.r_[np.ones(10, int), np.zeros(10, int)])
    return tmp_path


def test_fit_score_monitor(demo_files, capsys):
    d = demo_files
    assert main(["fit", "--data", str(d / "pos.npz"), "--model", "hmm", "--num-states", "3", "--out", str(d / "model")]) == 0
    assert "saved to" in capsys.readouterr().out
    assert main(["score", "--model", str(d / "model"), "--data", str(d / "test.csv"), "--csv", str(d / "scores.csv")]) == 0
    out = capsys.readouterr().out
    assert "viterbi" in out and (d / "scores.csv").exists()
    assert len((d / "scores.csv").read_text().strip().splitlines()) == 21
    assert main(["monitor", "--model", str(d / "model"), "--positives", str(d / "pos.npz"), "--negatives", "reversed", "--test", str(d / "test.csv")]) == 0
    out = capsys.readouterr().out
    f1 = float(out.strip().splitlines()[-1].split(":")[-1])
    assert f1 > 0.9
    with pytest.raises(SystemExit, match="already exists|exists"):
        main(["fit", "--data", str(d / "pos.npz"), "--model", "hmm", "--num-states", "3", "--out", str(d / "model")])


def test_cli_errors_are_clear(demo_files):
    d = demo_files
    with pytest.raises(SystemExit, match="no such file"):
        main(["score", "--model", str(d / "model"), "--data", str(d / "missing.npz")])
    with pytest.raises(SystemExit, match="error"):
        main(["score", "--model", str(d / "nothing-here"), "--data", str(d / "pos.npz")])
    with pytest.raises(SystemExit, match="larger than"):
        main(["fit", "--data", str(d / "pos.npz"), "--model", "hmm", "--num-states", "500", "--out", str(d / "m2")])


def test_experiment_monitoring_writes_results_and_resumes(tmp_path, capsys):
    """A tiny protocol (1 shape, Gaussian HMM, K in {2, 3}, 2 repeats, 2 families) end to end."""
    out = tmp_path / "mon"
    args = ["experiment", "monitoring", "--shapes", "Angle", "--models", "hmm", "--num-states", "2", "3",
            "--repeats", "2", "--families", "truncation", "detour", "--out", str(out)]
    assert main(args) == 0
    printed = capsys.readouterr().out
    assert "| hmm | cross-fit-folds |" in printed and "## detour" in printed and "K-free ensemble" in printed
    summary = json.loads((out / "results.json").read_text())
    assert summary["families"] == ["truncation", "detour"]
    per_row = summary["models"]["hmm"]
    assert set(per_row) == {"2", "3", "ensemble", "select", "mean_over_K"}
    for family in ("truncation", "detour"):
        for row in ("2", "3", "ensemble", "select", "mean_over_K"):
            for variant in ("in-sample", "cross-fit", "cross-fit-folds"):
                for score in ("f1", "auc", "best_f1"):
                    v = per_row[row][f"{family}/nm/2d/{variant}/{score}"]
                    assert 0.0 <= v["mean"] <= 1.0 and v["n"] == 2 and v["ci95"] is not None and v["ci95"] >= 0
                f1 = per_row[row][f"{family}/nm/2d/{variant}/f1"]["mean"]
                assert per_row[row][f"{family}/nm/2d/{variant}/best_f1"]["mean"] >= f1 - 1e-12
        assert per_row["select"][f"{family}/nm/2d/cross-fit/chosen_K"]["mean"] in (2.0, 2.5, 3.0)
        assert per_row["3"][f"{family}/reversed/1d/in-sample/f1"]["n"] == 2
        for variant in ("in-sample", "cross-fit", "cross-fit-folds"):
            assert (out / f"f1_vs_k_{family}_{variant}.png").exists()
    assert "end_offset/nm/2d/in-sample/f1" not in per_row["2"]
    assert (out / "table.md").exists() and (out / "em_traces.png").exists()
    lines = (out / "results.jsonl").read_text().splitlines()
    assert len(lines) == 2 * 4  # 2 repeats x (2 K + 2 K-free rows)
    with pytest.raises(FileExistsError):
        main(args)
    assert main(args + ["--resume"]) == 0
    assert (out / "results.jsonl").read_text().splitlines() == lines  # nothing redone
    with pytest.raises(SystemExit):
        main(["experiment", "monitoring", "--families", "wobble", "--out", str(tmp_path / "x")])


def test_experiment_transfer_tiny(tmp_path, capsys):
    out = tmp_path / "tr"
    args = ["experiment", "transfer", "--pairs", "JShape:JShape_2", "--num-states", "3", "--repeats", "1", "--traversal-steps", "2", "--out", str(out)]
    assert main(args) == 0
    assert "fine-tune" in capsys.readouterr().out
    summary = json.loads((out / "results.json").read_text())
    ft = summary["fine-tune"]["3"]
    assert set(ft) == {"cflow fine-tuned", "cflow target only", "hmm target only", "cflow source only"}
    assert all(0.0 <= v["mean"] <= 1.0 for v in ft.values())
    assert set(summary["traversal"]) == {"1", "2"}
    assert summary["traversal"]["1"]["transferred states"]["mean"] >= 5
    assert (out / "table.md").exists() and (out / "transfer_fine-tune.png").exists()


def test_summary_averages_scalars_and_ignores_traces():
    from scipy import stats

    from cflow_jax.experiments.monitoring import MonitoringProtocol, summarize

    protocol = MonitoringProtocol(shapes=("Angle",), models=("hmm",), num_states=(3,), repeats=2)
    records = [
        {"key": {"shape": "Angle", "model": "hmm", "repeat": r, "K": 3}, "failed": False, "converged": True,
         "truncation/nm/2d/in-sample/f1": f1, "train_ll_per_kf": -1.0, "iterations": n, "trace_per_kf": [-2.0] * n}
        for r, (f1, n) in enumerate([(0.5, 3), (1.0, 5)])
    ]
    entry = summarize(records, protocol)["models"]["hmm"]["3"]
    half = stats.t.ppf(0.975, 1) * np.std([0.5, 1.0], ddof=1) / np.sqrt(2)
    assert entry["truncation/nm/2d/in-sample/f1"] == pytest.approx({"mean": 0.75, "std": np.std([0.5, 1.0], ddof=1), "ci95": half, "n": 2})
    assert entry["iterations"]["mean"] == 4.0 and entry["stopped_on_criterion"] == 2
    assert "trace_per_kf" not in entry
