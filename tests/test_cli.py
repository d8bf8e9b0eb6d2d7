"""Every CLI command on a tiny configuration, end to end."""

import json
import os
import subprocess
import sys
from pathlib import Path

import jax
import numpy as np
import pytest

import cflow_jax as cj
from cflow_jax.experiments import transfer
from cflow_jax.experiments.models import MODEL_KINDS
from cflow_jax.cli import build_parser, main
from cflow_jax.monitor.defaults import DEFAULT_CROSS_FIT_SET, IN_SAMPLE_SET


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
    cj.save_csv(test, tmp_path / "test.csv", labels=np.r_[np.ones(10, int), np.zeros(10, int)], demo_ids=np.arange(100, 120), feature_names=["x", "y"])
    # one labelled training file: 8 successes and 8 failures (near-misses: stopped short), mixed order
    train_pos, train_neg = seqs(8), [s[: max(2, len(s) - 3)] for s in seqs(8)]
    order = rng.permutation(16)
    train = cj.Demos.from_sequences([(train_pos + train_neg)[i] for i in order])
    labels = np.r_[np.ones(8, int), np.zeros(8, int)][order]
    cj.save_csv(train, tmp_path / "train.csv", labels=labels, demo_ids=[f"d{i}" for i in range(16)], feature_names=["x", "y"])
    return tmp_path


def test_fit_score_monitor(demo_files, capsys):
    d = demo_files
    assert main(["fit", "--data", str(d / "pos.npz"), "--model", "hmm", "--num-states", "3", "--out", str(d / "model")]) == 0
    assert "saved to" in capsys.readouterr().out
    assert main(["score", "--model", str(d / "model"), "--data", str(d / "test.csv"), "--csv", str(d / "scores.csv")]) == 0
    out = capsys.readouterr().out
    assert "viterbi" in out and (d / "scores.csv").exists()
    rows = (d / "scores.csv").read_text().strip().splitlines()
    assert len(rows) == 21 and [r.split(",")[0] for r in rows[1:]] == [str(i) for i in range(100, 120)]
    assert main(["monitor", "--model", str(d / "model"), "--positives", str(d / "pos.npz"), "--negatives", "reversed", "--test", str(d / "test.csv")]) == 0
    out = capsys.readouterr().out
    f1 = float(out.strip().splitlines()[-1].split(":")[-1])
    assert f1 > 0.9
    with pytest.raises(SystemExit, match="already exists|exists"):
        main(["fit", "--data", str(d / "pos.npz"), "--model", "hmm", "--num-states", "3", "--out", str(d / "model")])


def test_fit_of_a_flow_chooses_its_capacity_over_the_files_demonstrations(demo_files, capsys):
    d = demo_files
    args = ["fit", "--data", str(d / "train.csv"), "--model", "cflow", "--num-states", "2", "--max-iters", "3", "--out", str(d / "flow")]
    assert main(args) == 0
    out = capsys.readouterr().out
    assert "chosen on 5 folds of held-out demonstrations" in out  # 8 demo ids, at most 5 folds
    model = cj.load(d / "flow")
    assert model.config.capacity == "fixed" and model.info.capacity.num_folds == 5
    assert model.info.capacity.describe() in out
    if model.info.capacity.gaussian:  # level 0 says what it is in words
        assert "the flow is the identity: a Gaussian HMM" in out


def test_a_saved_monitor_scores_new_files(demo_files, capsys):
    d = demo_files
    assert _fit_cli(d, d / "train.csv", "m") == 0
    args = ["monitor", "--model", str(d / "m"), "--train", str(d / "train.csv"), "--test", str(d / "test.csv"), "--save", str(d / "mon"),
            "--feature-set", "goal_dims"]  # a set whose width depends on the data, through save, load and score
    assert main(args) == 0
    rows, _, head = _monitor_rows(capsys.readouterr().out)
    assert any(line.startswith(f"monitor saved to {d / 'mon'}") for line in head) and any("'goal_dims' features" in line for line in head)
    back = cj.load(d / "mon")
    assert back.feature_set == "goal_dims" and back.weights.shape == (2 + back.model.num_features,)
    with pytest.raises(SystemExit, match="already exists"):
        main(args)  # refused before fitting
    capsys.readouterr()
    assert main(["score", "--monitor", str(d / "mon"), "--data", str(d / "test.csv"), "--csv", str(d / "s.csv")]) == 0
    out = capsys.readouterr().out.strip().splitlines()
    start = next(i for i, line in enumerate(out) if line.split()[:1] == ["demo_id"])
    scored = [line.split() for line in out[start + 1 : start + 21]]
    # The saved monitor gives the verdicts and margins the fitting run printed.
    assert [r[5] for r in scored] == [r[2] for r in rows]
    np.testing.assert_allclose([float(r[6]) for r in scored], [float(r[3]) for r in rows], atol=2e-3)  # p_success
    np.testing.assert_allclose([float(r[7]) for r in scored], [float(r[4]) for r in rows], atol=2e-3)  # margin
    header = (d / "s.csv").read_text().splitlines()[0]
    assert header.split(",")[5:8] == ["success", "p_success", "margin"]
    with pytest.raises(SystemExit, match="one of them"):
        main(["score", "--data", str(d / "test.csv")])
    with pytest.raises(SystemExit, match="not a monitor saved by cflow-jax monitor --save; a goal model goes to --model"):
        main(["score", "--monitor", str(d / "m"), "--data", str(d / "test.csv")])
    # a monitor's directory passed as a model says which it is and which option takes it
    for command in (["score", "--model", str(d / "mon"), "--data", str(d / "test.csv")],
                    ["monitor", "--model", str(d / "mon"), "--train", str(d / "train.csv"), "--test", str(d / "test.csv")]):
        with pytest.raises(SystemExit, match="holds a Monitor, not a goal model saved by cflow-jax fit; a saved monitor goes to --monitor"):
            main(command)


def test_cli_errors_are_clear(demo_files):
    d = demo_files
    with pytest.raises(SystemExit, match="no such file"):
        main(["score", "--model", str(d / "model"), "--data", str(d / "missing.npz")])
    with pytest.raises(SystemExit, match="error"):
        main(["score", "--model", str(d / "nothing-here"), "--data", str(d / "pos.npz")])
    with pytest.raises(SystemExit, match="larger than"):
        main(["fit", "--data", str(d / "pos.npz"), "--model", "hmm", "--num-states", "500", "--out", str(d / "m2")])


def _fit_cli(d, data, out, *extra):
    return main(["fit", "--data", str(data), "--model", "hmm", "--num-states", "3", "--out", str(d / out), *extra])


def test_fit_on_a_labelled_file_uses_only_its_successes(demo_files, capsys):
    d = demo_files
    assert _fit_cli(d, d / "train.csv", "m") == 0
    assert "fitting on its 8 successes (label 1); 8 failures (label 0) left out" in capsys.readouterr().out
    demos, _, labels = cj.load_csv(d / "train.csv")
    expected = cj.fit(cj.GaussianHMMConfig(num_states=3), demos[np.flatnonzero(labels == 1)], key=0)
    np.testing.assert_array_equal(np.asarray(cj.load(d / "m").emission.means), np.asarray(expected.emission.means))


@pytest.mark.parametrize("spelling", ["Label", "labels", "LABEL"])
def test_label_header_spellings_are_not_features(demo_files, spelling, capsys):
    d = demo_files
    text = (d / "train.csv").read_text().splitlines()
    (d / "spelled.csv").write_text("\n".join([text[0].replace("label", spelling)] + text[1:]) + "\n")
    assert _fit_cli(d, d / "spelled.csv", "m") == 0
    assert "8 successes" in capsys.readouterr().out and cj.load(d / "m").num_features == 2


def test_out_is_checked_before_fitting(demo_files, monkeypatch):
    d = demo_files

    def no_fit(*args, **kwargs):
        raise AssertionError("fit ran before the --out check")

    monkeypatch.setattr(cj, "fit", no_fit)
    (d / "taken").mkdir()
    with pytest.raises(SystemExit, match="already exists: pass --overwrite"):
        _fit_cli(d, d / "pos.npz", "taken")
    (d / "foreign").mkdir()
    (d / "foreign" / "notes.txt").write_text("mine")
    with pytest.raises(SystemExit, match="not a cflow_jax checkpoint"):
        _fit_cli(d, d / "pos.npz", "foreign", "--overwrite")
    assert (d / "foreign" / "notes.txt").read_text() == "mine"


def test_model_choices_are_checked_by_argparse_and_match_the_experiments(demo_files, capsys):
    from cflow_jax import cli
    from cflow_jax.experiments import models

    assert set(cli.MODEL_KINDS) == set(models.MODEL_KINDS) and cli.REFERENCE_KINDS == models.REFERENCE_KINDS
    assert cli.NEAR_MISS_FAMILIES == cj.datasets.NEAR_MISS_FAMILIES
    assert cli.FEATURE_SETS == tuple(cj.monitor.FEATURE_SETS)
    from cflow_jax.cli import files as _cli_files
    from cflow_jax.storage import io as checkpoint

    assert _cli_files.CHECKPOINT_META_FILE == checkpoint.META_FILE
    with pytest.raises(SystemExit) as err:
        _fit_cli(demo_files, demo_files / "pos.npz", "m", "--model", "gmm")
    assert err.value.code == 2 and "invalid choice: 'gmm'" in capsys.readouterr().err


def test_parsing_imports_no_jax_and_help_is_fast():
    code = (
        "import sys, time; t = time.perf_counter(); from cflow_jax import cli; "
        "cli.build_parser().parse_args(['fit', '--data', 'a.csv', '--out', 'm']); "
        "print(sorted(m for m in ('jax', 'numpy', 'orbax', 'matplotlib') if m in sys.modules), time.perf_counter() - t)"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.split()
    assert out[0] == "[]"
    help_run = subprocess.run([sys.executable, "-m", "cflow_jax.cli", "monitor", "--help"], capture_output=True, text=True, check=True)
    assert "--train" in help_run.stdout and "cross-fitted by default" in help_run.stdout


def test_help_gives_every_default_and_a_line_per_model_kind(capsys):
    from cflow_jax import cli
    from cflow_jax.experiments.monitoring import MonitoringProtocol
    from cflow_jax.experiments.transfer import TransferProtocol
    from cflow_jax.monitor import one_model as monitor_fit

    assert monitor_fit.DEFAULT_CROSS_FIT_SET == DEFAULT_CROSS_FIT_SET  # one constant

    with pytest.raises(SystemExit):
        main(["fit", "--help"])
    text = " ".join(capsys.readouterr().out.split())  # unwrapped
    assert "the model kind, see below (default: hmm)" in text and "hidden states K (default: 5)" in text and "(default: 0)" in text
    for kind, line in cli.MODEL_KINDS.items():
        assert f"{kind} {line}" in text
    assert "Which kind: hmm (the default)" in text
    with pytest.raises(SystemExit):
        main(["monitor", "--help"])
    text = " ".join(capsys.readouterr().out.split()).replace("- ", "-")  # unwrapped, hyphenated line breaks joined
    assert f"default: '{DEFAULT_CROSS_FIT_SET}' when cross-fitted" in text and "(default: 2d)" in text
    assert "default: the seed the model was fitted with" in text
    with pytest.raises(SystemExit):
        main(["experiment", "--help"])
    text = " ".join(capsys.readouterr().out.split())
    # the experiments' own default, as their protocols have it, and the API's, from the one constant
    assert MonitoringProtocol().feature_set == TransferProtocol().feature_set == IN_SAMPLE_SET
    assert f"(default: '{IN_SAMPLE_SET}', the thesis' two" in text and f"'{DEFAULT_CROSS_FIT_SET}' is the default of a cross-fitted" in text




def test_argument_and_file_errors_come_before_jax(demo_files):
    d = demo_files
    (d / "bad_header.csv").write_text("x,y\n1,2\n")
    (d / "bad_label.csv").write_text("demo_id,keyframe,a,label\n0,0,1,maybe\n0,1,2,maybe\n")
    (d / "no_label.csv").write_text("demo_id,keyframe,a\n0,0,1\n0,1,2\n")
    (d / "not_a_checkpoint").mkdir()
    cases = [
        (["fit", "--data", "missing.csv", "--out", "m"], "no such file: missing.csv"),
        (["fit", "--data", "bad_header.csv", "--out", "m"], "missing column(s) ['demo_id', 'keyframe']"),
        (["fit", "--data", "bad_label.csv", "--out", "m"], "neither success nor failure"),
        (["fit", "--data", "pos.npz", "--num-states", "0", "--out", "m"], "0 is not an integer >= 1"),
        (["score", "--model", "missing_dir", "--data", "pos.npz"], "no such checkpoint directory"),
        (["score", "--model", "not_a_checkpoint", "--data", "pos.npz"], "not a cflow_jax checkpoint"),
        (["monitor", "--model", "missing_dir", "--train", "train.csv", "--test", "test.csv"], "no such checkpoint directory"),
    ]
    script = (
        "import contextlib, io, json, sys\n"
        "from cflow_jax.cli import main\n"
        "out = []\n"
        f"for args, _ in {cases!r}:\n"
        "    err = io.StringIO()\n"
        "    try:\n"
        "        with contextlib.redirect_stderr(err):\n"
        "            main(args)\n"
        "    except SystemExit as e:\n"
        "        out.append(str(e.code) + err.getvalue())\n"
        "print(json.dumps({'errors': out, 'jax': 'jax' in sys.modules}))\n"
    )
    env = {**os.environ, "PYTHONPATH": str(Path(cj.__file__).parents[1])}
    run = subprocess.run([sys.executable, "-c", script], cwd=d, capture_output=True, text=True, env=env, check=True)
    result = json.loads(run.stdout)
    assert not result["jax"]
    assert len(result["errors"]) == len(cases)
    for (_, expected), got in zip(cases, result["errors"]):
        assert expected in got




def _monitor_rows(out: str):
    lines = out.strip().splitlines()
    start = next(i for i, line in enumerate(lines) if line.split()[:5] == ["demo_id", "label", "verdict", "p_success", "margin"])
    return [line.split() for line in lines[start + 1 : -1]], lines[-1], lines[:start]


def test_monitor_cross_fits_one_labelled_file_by_demo_id(demo_files, capsys):
    d = demo_files
    assert _fit_cli(d, d / "train.csv", "m") == 0
    capsys.readouterr()
    assert main(["monitor", "--model", str(d / "m"), "--train", str(d / "train.csv"), "--test", str(d / "test.csv")]) == 0
    rows, last, head = _monitor_rows(capsys.readouterr().out)
    assert any("cross-fitted, 8 refits over 8 demonstration groups" in h for h in head)
    assert [r[0] for r in rows] == [str(i) for i in range(100, 120)]
    assert [r[1] for r in rows] == ["success"] * 10 + ["failure"] * 10
    # The same monitor through the API: out-of-fold features, one fold per demo_id.
    demos, ids, labels = cj.load_csv(d / "train.csv")
    pos, neg = np.flatnonzero(labels == 1), np.flatnonzero(labels == 0)
    model = cj.load(d / "m")
    mon = cj.fit_monitor(model, demos[pos], demos[neg], cross_fit=True, groups=(ids[pos], ids[neg]), key=0)
    test, _, test_labels = cj.load_csv(d / "test.csv")
    margin = np.asarray(mon.decision_function(test))  # what the monitor decides (its fold models, averaged)
    np.testing.assert_allclose([float(r[4]) for r in rows], margin, atol=1e-3)
    np.testing.assert_allclose([float(r[3]) for r in rows], np.asarray(mon.predict_proba(test)), atol=1e-3)
    assert [r[2] for r in rows] == ["success" if m >= 0 else "failure" for m in margin]
    f1 = cj.metrics.macro_f1(test_labels == 1, margin >= 0)
    assert last.endswith(f"macro-F1 against the file's labels: {f1:.3f}")
    assert mon.info.num_refits == 8


def test_fit_defaults_to_the_gaussian_hmm_and_monitor_prints_what_it_decides_on_with_the_fits_seed(demo_files, capsys):
    from cflow_jax.monitor.features import feature_names

    d = demo_files
    assert main(["fit", "--data", str(d / "train.csv"), "--num-states", "3", "--seed", "3", "--out", str(d / "m")]) == 0
    model = cj.load(d / "m")
    assert isinstance(model.config, cj.GaussianHMMConfig) and model.info.key.tolist() == [0, 3]
    capsys.readouterr()
    assert main(["monitor", "--model", str(d / "m"), "--train", str(d / "train.csv"), "--test", str(d / "test.csv"),
                 "--save", str(d / "mon"), "--verbose", "--csv", str(d / "table.csv")]) == 0
    out = capsys.readouterr().out
    mon = cj.load(d / "mon")
    assert all(m.info.key.tolist() == [0, 3] for m in mon.fold_models)  # refitted with the fit's seed, no --seed
    header = next(line.split() for line in out.splitlines() if line.startswith("demo_id"))
    test = cj.load_csv(d / "test.csv")[0]
    names = [n.replace("goal_log_likelihood_0", "goal_log_likelihood_x").replace("goal_log_likelihood_1", "goal_log_likelihood_y")
             for n in feature_names(mon.feature_set, model.num_features)]
    assert header == ["demo_id", "label", "verdict", "p_success", "margin", "p_value", *names] and "log_terminal_probability" in names
    dims = [n for n in header if n.startswith("goal_log_likelihood_")]
    assert dims in ([], ["goal_log_likelihood_x", "goal_log_likelihood_y"])  # by-dimension columns carry the header's names
    rows, _, _ = _monitor_rows(out)
    np.testing.assert_allclose(np.array([r[6:] for r in rows], float), np.asarray(mon.scoring_features(test)), atol=2e-3)
    np.testing.assert_allclose([float(r[5]) for r in rows], mon.p_value(test), atol=2e-3)
    with open(d / "table.csv") as f:
        written = [line.strip().split(",") for line in f]
    assert written[0] == header and [r[:2] for r in written[1:]] == [r[:2] for r in rows]


def test_monitor_table_fits_100_characters_without_verbose(demo_files, capsys):
    d = demo_files
    assert main(["fit", "--data", str(d / "train.csv"), "--num-states", "3", "--out", str(d / "m")]) == 0
    capsys.readouterr()
    assert main(["monitor", "--model", str(d / "m"), "--train", str(d / "train.csv"), "--test", str(d / "test.csv")]) == 0
    rows, _, head = _monitor_rows(capsys.readouterr().out)
    table = [" ".join(r) for r in rows]
    assert len(rows[0]) == 6 and all(len(line) <= 100 for line in head + table)




def test_monitor_group_column_and_in_sample_option(demo_files, capsys):
    d = demo_files
    demos, ids, labels = cj.load_csv(d / "train.csv")
    groups = np.array([int(i[1:]) % 4 for i in ids])  # 4 demonstrations, each with several sequences
    cj.save_csv(demos, d / "grouped.csv", labels=labels, demo_ids=ids, groups=groups)
    assert _fit_cli(d, d / "grouped.csv", "m") == 0
    capsys.readouterr()
    args = ["monitor", "--model", str(d / "m"), "--train", str(d / "grouped.csv"), "--test", str(d / "test.csv")]
    assert main(args) == 0
    out = capsys.readouterr().out
    prose = " ".join(out.split())  # the prose lines are wrapped at 100 characters
    assert "over 4 demonstration groups" in prose
    # cross-fitted, the CLI takes the API's default set and decides as the API does
    model = cj.load(d / "m")
    pos, neg = np.flatnonzero(labels == 1), np.flatnonzero(labels == 0)
    api = cj.fit_monitor(model, demos[pos], demos[neg], groups=(groups[pos], groups[neg]), key=0)
    assert DEFAULT_CROSS_FIT_SET == "auto" and api.info.feature_scores is not None and f"'{api.feature_set}' features:" in prose
    assert f"evidence: {api.feature_choice}" in prose  # the set chosen, with the candidates' nested scores
    rows, _, _ = _monitor_rows(out)
    expected = np.asarray(api.decision_function(cj.load_csv(d / "test.csv")[0]))
    np.testing.assert_allclose([float(r[4]) for r in rows], expected, atol=1e-3)
    assert main(args + ["--feature-set", "auto"]) == 0
    auto = cj.fit_monitor(model, demos[pos], demos[neg], groups=(groups[pos], groups[neg]), key=0, feature_set="auto")
    assert f"evidence: {auto.feature_choice}" in " ".join(capsys.readouterr().out.split())
    assert main(args + ["--no-cross-fit"]) == 0
    rows, _, head = _monitor_rows(capsys.readouterr().out)
    assert any(line.endswith("'thesis' features: in-sample") for line in head)
    mon = cj.fit_monitor(model, demos[pos], demos[neg], cross_fit=False)
    expected = np.asarray(mon.decide(cj.monitor_features(model, cj.load_csv(d / "test.csv")[0])))
    np.testing.assert_allclose([float(r[4]) for r in rows], expected, atol=1e-3)


def test_monitor_argument_errors(demo_files):
    d = demo_files
    base = ["monitor", "--model", str(d / "model"), "--test", str(d / "test.csv")]
    _fit_cli(d, d / "pos.npz", "model")
    with pytest.raises(SystemExit, match="either as --train"):
        main(base)
    with pytest.raises(SystemExit, match="has no label column"):
        main(base + ["--train", str(d / "pos.npz")])
    with pytest.raises(SystemExit, match="needs --negatives"):
        main(base + ["--positives", str(d / "pos.npz")])
    (d / "odd.csv").write_text("demo_id,keyframe,a,b,label\n0,0,1,2,maybe\n")
    with pytest.raises(SystemExit, match="neither success nor failure"):
        main(base + ["--train", str(d / "odd.csv")])
    # a test file of another width fails before any fitting, naming --test
    demos, ids, labels = cj.load_csv(d / "test.csv")
    cj.save_csv([np.c_[s, s[:, :1]] for s in demos.to_sequences()], d / "wide.csv", labels=labels)
    train = ["monitor", "--model", str(d / "model"), "--positives", str(d / "pos.npz"), "--negatives", "reversed"]
    with pytest.raises(SystemExit, match=r"--test .*wide.csv has 3 feature columns, the model 2"):
        main(train + ["--test", str(d / "wide.csv")])


def test_experiment_monitoring_writes_results_and_resumes(tmp_path, capsys):
    """A tiny protocol (1 shape, Gaussian HMM, K in {2, 3}, 2 repeats, 2 families) end to end."""
    out = tmp_path / "mon"
    args = ["experiment", "monitoring", "--shapes", "Angle", "--models", "hmm", "--num-states", "2", "3",
            "--repeats", "2", "--families", "truncation", "detour", "--out", str(out)]
    assert main(args) == 0
    printed = capsys.readouterr().out
    assert "| hmm | cross-fit-folds |" in printed and "## detour" in printed and "K-free ensemble" in printed
    assert printed.startswith(f"figure: {out / 'overview.png'}\n") and "| hmm | default |" in printed  # the library's default monitor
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
    # The reported in-sample F1 of repeat 0, K=3, truncation, recomputed through the public API.
    records = [json.loads(line) for line in (out / "results.jsonl").read_text().splitlines()]
    rec = next(r for r in records if r["key"]["repeat"] == 0 and r["key"]["K"] == 3)
    k_data, k_split = jax.random.split(jax.random.PRNGKey(0))
    data = cj.datasets.lasa_keyframes("Angle", k_data, near_miss="truncation")
    train, test = cj.datasets.train_test_split(data, k_split, 0.3)
    model = cj.fit(cj.GaussianHMMConfig(num_states=3), train.success, key=0)
    y_true = np.r_[np.ones(len(test.success)), np.zeros(len(test.near_miss))].astype(bool)
    in_sample = cj.fit_monitor(model, train.success, train.near_miss, features="2d", cross_fit=False)
    f1 = cj.metrics.macro_f1(y_true, np.r_[in_sample.predict(model, test.success), in_sample.predict(model, test.near_miss)])
    assert rec["truncation/nm/2d/in-sample/f1"] == pytest.approx(f1, abs=1e-9)
    lines = (out / "results.jsonl").read_text().splitlines()
    assert len(lines) == 2 * 4  # 2 repeats x (2 K + 2 K-free rows)
    with pytest.raises(FileExistsError):
        main(args)
    assert main(args + ["--resume"]) == 0
    assert (out / "results.jsonl").read_text().splitlines() == lines  # nothing redone
    assert "Shapes Angle; 2 training demos per shape, 2 repeats, features thesis." in (out / "table.md").read_text()
    with pytest.raises(SystemExit, match="another protocol .*num_states"):  # resumed under other settings: refused
        main(args[:7] + ["3"] + args[9:] + ["--resume"])
    assert (out / "results.jsonl").read_text().splitlines() == lines
    with pytest.raises(SystemExit):
        main(["experiment", "monitoring", "--families", "wobble", "--out", str(tmp_path / "x")])


def test_experiment_monitoring_trains_on_the_demos_asked_for(tmp_path, capsys):
    out = tmp_path / "mon3"
    args = ["experiment", "monitoring", "--shapes", "Angle", "--models", "hmm", "--num-states", "3", "--repeats", "1",
            "--families", "truncation", "--no-cross-fit", "--out", str(out)]
    assert main(args + ["--train-demos", "3"]) == 0
    assert "3 training demos per shape" in capsys.readouterr().out
    rec = next(json.loads(line) for line in (out / "results.jsonl").read_text().splitlines())
    k_data, k_split = jax.random.split(jax.random.PRNGKey(0))
    data = cj.datasets.lasa_keyframes("Angle", k_data, near_miss="truncation")
    train, test = cj.datasets.train_test_split(data, k_split, 3 / 7)
    assert len(np.unique(train.success_ids)) == 3
    model = cj.fit(cj.GaussianHMMConfig(num_states=3), train.success, key=0)
    mon = cj.fit_monitor(model, train.success, train.near_miss, features="2d", cross_fit=False)
    y_true = np.r_[np.ones(len(test.success)), np.zeros(len(test.near_miss))].astype(bool)
    f1 = cj.metrics.macro_f1(y_true, np.r_[mon.predict(model, test.success), mon.predict(model, test.near_miss)])
    assert rec["truncation/nm/2d/in-sample/f1"] == pytest.approx(f1, abs=1e-9)
    with pytest.raises(SystemExit, match="cross-fitting needs 2"):
        main(args[:-3] + ["--out", str(tmp_path / "one"), "--train-demos", "1"])
    with pytest.raises(SystemExit, match="trains 7 of the 7"):
        main(args + ["--train-demos", "7"])
    with pytest.raises(SystemExit, match="--target-demos"):
        main(["experiment", "transfer", "--train-demos", "3", "--out", str(tmp_path / "t")])
    with pytest.raises(SystemExit, match="--one-at-a-time is for monitoring"):
        main(["experiment", "transfer", "--one-at-a-time", "--out", str(tmp_path / "t")])
    # one unit at a time (monitoring.run(side_by_side=False)): the same records as the run above
    assert main(args[:-1] + [str(tmp_path / "alone"), "--train-demos", "3", "--one-at-a-time"]) == 0
    records = lambda folder: [{k: v for k, v in json.loads(line).items() if k != "fit_seconds"}
                              for line in (folder / "results.jsonl").read_text().splitlines()]
    assert records(tmp_path / "alone") == records(out)


def test_experiment_models_name_the_rows_of_each_experiment(tmp_path, capsys):
    out = tmp_path / "tr"
    args = ["experiment", "transfer", "--pairs", "JShape:JShape_2", "--num-states", "3", "--repeats", "1", "--target-demos", "1",
            "--models", "state traversal", "hmm target only", "--out", str(out)]
    assert main(args) == 0
    summary = json.loads((out / "results.json").read_text())
    assert set(summary["by_n"]["1"]) == {"state traversal", "hmm target only"}
    assert "state traversal - hmm target only" in summary["paired"]
    assert "| hmm source only" not in (out / "table.md").read_text()
    with pytest.raises(SystemExit, match="unknown transfer models"):
        main(["experiment", "transfer", "--models", "hmm", "--out", str(tmp_path / "x")])
    with pytest.raises(SystemExit, match="unknown model kinds"):
        main(["experiment", "monitoring", "--models", "state traversal", "--out", str(tmp_path / "y")])


def _transfer_unit_zero(near_miss="truncation"):
    """Repeat 0 of the tiny JShape -> JShape_2 transfer run through the public API: the source's
    training data, the one target demo's (successes, near-misses) and test_f1(monitor) on the last 4 demos."""
    k_src, k_tgt, k_ssplit, k_order = jax.random.split(jax.random.PRNGKey(0), 4)
    src_train, _ = cj.datasets.train_test_split(cj.datasets.lasa_keyframes("JShape", k_src), k_ssplit, 0.3)
    target = cj.datasets.lasa_keyframes("JShape_2", k_tgt, near_miss=near_miss)
    order = np.asarray(jax.random.permutation(k_order, 7))

    def demos_of(ids):
        return target.success[np.isin(target.success_ids, ids)], target.near_miss[np.isin(target.near_miss_ids, ids)]

    test_s, test_nm = demos_of(order[3:])
    y_true = np.r_[np.ones(len(test_s)), np.zeros(len(test_nm))].astype(bool)

    def test_f1(mon):
        return cj.metrics.macro_f1(y_true, np.r_[mon.predict(test_s), mon.predict(test_nm)])

    return src_train, demos_of(order[:1]), test_f1


def _target_only_f1(train_s, train_nm, test_f1, feature_set):
    """The cross-fitted monitor of a Gaussian HMM on one target demo: 3 folds over its keyframe draws."""
    hmm = cj.fit(cj.GaussianHMMConfig(num_states=3), train_s, key=0)
    mon = cj.fit_monitor(hmm, train_s, train_nm, features="2d", feature_set=feature_set,
                         groups=(np.arange(len(train_s)), np.arange(len(train_nm))), num_folds=3)
    assert mon.info.num_refits == 3
    return test_f1(mon)


@pytest.mark.slow
def test_experiment_transfer_tiny(tmp_path, capsys, monkeypatch):
    # Every row of the table, the C-FlowHMM rows with small flows and few EM iterations (still
    # choosing their capacity): what is checked here is the rows' plumbing, which the Gaussian
    # HMM rows check number for number below.
    small_cflow = dict(num_layers=2, hidden_width=16, hidden_layers=1, m_step_steps=10, max_iters=15)
    monkeypatch.setitem(MODEL_KINDS, "cflow", lambda k: cj.CFlowHMMConfig(num_states=k, **small_cflow))
    out = tmp_path / "tr"
    args = ["experiment", "transfer", "--pairs", "JShape:JShape_2", "--num-states", "3", "--repeats", "1", "--target-demos", "1", "--out", str(out)]
    assert main(args) == 0
    assert "cross-fit f1" in capsys.readouterr().out
    summary = json.loads((out / "results.json").read_text())
    assert set(summary["by_n"]) == {"1"}
    assert set(summary["by_n"]["1"]) == set(transfer.MODELS)
    cells = [c for models in summary["by_n"].values() for m in models.values() for k, c in m.items() if k.endswith(("f1", "auc"))]
    assert all(0.0 <= c["mean"] <= 1.0 for c in cells)
    rows = summary["by_n"]["1"]
    diff = summary["paired"]["state traversal - hmm target only"]["1"]["mean"]
    assert diff == pytest.approx(rows["state traversal"]["cross-fit f1"]["mean"] - rows["hmm target only"]["cross-fit f1"]["mean"])
    diff = summary["paired_auc"]["cflow fine-tuned - cflow target only"]["1"]["mean"]
    assert diff == pytest.approx(rows["cflow fine-tuned"]["cross-fit auc"]["mean"] - rows["cflow target only"]["cross-fit auc"]["mean"])
    best = summary["best"]["1"]  # the best transferred row (source-only rows are not transfers) against the best target-only row
    transferred = [m for m in transfer.MODELS if m.endswith(("state traversal", "fine-tuned", "pooled"))]
    assert best["transferred"] == max(transferred, key=lambda m: rows[m]["cross-fit f1"]["mean"])
    assert best["target only"] == max(("hmm target only", "cflow target only"), key=lambda m: rows[m]["cross-fit f1"]["mean"])
    assert best["mean"] == pytest.approx(rows[best["transferred"]]["cross-fit f1"]["mean"] - rows[best["target only"]]["cross-fit f1"]["mean"])
    assert "## The best transferred row" in (out / "table.md").read_text()
    # Recomputed through the public API (repeat 0): the splits, State Traversal with one target
    # demo and its in-sample monitor, and the cross-fitted monitor of the target-only Gaussian HMM.
    src_train, (train_s, train_nm), test_f1 = _transfer_unit_zero()
    source = cj.fit(cj.GaussianHMMConfig(num_states=3), src_train.success, key=0)
    transferred = cj.state_traversal_transfer(source, train_s, key=0)
    stt = summary["by_n"]["1"]["state traversal"]
    assert stt["states"]["mean"] == transferred.num_states
    assert test_f1(cj.fit_monitor(transferred, train_s, train_nm, features="2d", cross_fit=False)) == pytest.approx(stt["in-sample f1"]["mean"], abs=1e-9)
    pooled = cj.fit(cj.GaussianHMMConfig(num_states=3), src_train.success.concatenate(train_s), key=0)  # multi-object pooling
    pooled_f1 = test_f1(cj.fit_monitor(pooled, train_s, train_nm, features="2d", cross_fit=False))
    assert pooled_f1 == pytest.approx(summary["by_n"]["1"]["hmm pooled"]["in-sample f1"]["mean"], abs=1e-9)
    # one demo: the experiment cross-fits over its keyframe draws, 3 folds
    assert _target_only_f1(train_s, train_nm, test_f1, "thesis") == pytest.approx(summary["by_n"]["1"]["hmm target only"]["cross-fit f1"]["mean"], abs=1e-9)
    assert (out / "table.md").exists() and (out / "transfer_cross-fit.png").exists() and (out / "transfer_in-sample.png").exists()
    with pytest.raises(SystemExit, match="one --num-states"):
        main(["experiment", "transfer", "--num-states", "3", "4", "--out", str(tmp_path / "x")])
    with pytest.raises(SystemExit, match="source shape, target shape"):
        main(["experiment", "transfer", "--pairs", "JShape", "--out", str(tmp_path / "x")])


def test_experiment_transfer_takes_a_near_miss_family_and_a_feature_set(tmp_path, capsys):
    out = tmp_path / "tr"
    args = ["experiment", "transfer", "--pairs", "JShape:JShape_2", "--num-states", "3", "--repeats", "1", "--target-demos", "1",
            "--models", "hmm target only", "--families", "end_offset", "--feature-set", "goal_dims", "--out", str(out)]
    assert main(args) == 0
    summary = json.loads((out / "results.json").read_text())
    assert summary["protocol"]["near_miss"] == "end_offset" and summary["protocol"]["feature_set"] == "goal_dims"
    assert "end_offset near-miss negatives, goal_dims features" in (out / "table.md").read_text()
    _, (train_s, train_nm), test_f1 = _transfer_unit_zero("end_offset")
    f1 = summary["by_n"]["1"]["hmm target only"]["cross-fit f1"]["mean"]
    assert _target_only_f1(train_s, train_nm, test_f1, "goal_dims") == pytest.approx(f1, abs=1e-9)
    assert _target_only_f1(train_s, train_nm, test_f1, "thesis") != pytest.approx(f1, abs=1e-9)  # the set reached the monitor
    with pytest.raises(SystemExit, match="another protocol .*near_miss: 'end_offset' there, 'detour' now"):
        main([a if a != "end_offset" else "detour" for a in args] + ["--resume"])  # one table, one family
    with pytest.raises(SystemExit, match="one --families"):
        main(["experiment", "transfer", "--families", "detour", "end_offset", "--out", str(tmp_path / "x")])
    with pytest.raises(SystemExit, match="feature_set must be one of"):
        main(["experiment", "transfer", "--feature-set", "auto", "--out", str(tmp_path / "x")])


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


def test_every_subcommand_has_a_description_and_every_option_a_help():
    import argparse

    parser = build_parser()
    subparsers = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    for name, sub in subparsers.choices.items():
        assert sub.description, f"cflow-jax {name} has no description"
        for action in sub._actions:
            if not isinstance(action, argparse._HelpAction):
                assert action.help, f"cflow-jax {name} {'/'.join(action.option_strings) or action.dest} has no help text"
