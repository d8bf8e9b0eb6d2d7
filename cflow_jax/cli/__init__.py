"""The ``cflow-jax`` command: thesis experiments on LASA, and fit / score / monitor on your own demos.

  cflow-jax experiment monitoring [--full] [--out DIR] [--resume]
  cflow-jax experiment multi-object [--full] [--out DIR] [--resume]
  cflow-jax experiment transfer [--full] [--out DIR] [--resume]
  cflow-jax fit --data demos.npz|.csv [--model hmm] [--num-states 5] --out MODEL_DIR
  cflow-jax score --model MODEL_DIR --data demos.npz|.csv [--csv scores.csv]
  cflow-jax monitor --model MODEL_DIR --train labelled.csv --test test.csv
  cflow-jax monitor --model MODEL_DIR --positives pos.npz --negatives neg.npz|reversed --test test.npz
  cflow-jax monitor --monitor MONITOR_DIR --stream   (keyframes on stdin, one JSON verdict per line out)
  cflow-jax demo      (a Gaussian HMM on an embedded example, in seconds)

Files: .npz (cj.save_npz) or long-format .csv (demo_id, keyframe, features..., and optional
label and group columns; cj.save_csv). A label is 1 (success) or 0 (failure); the group names
the demonstration a sequence was drawn from (default: its demo_id): whatever holds out
demonstrations (a flow's capacity search, the monitor's cross-fitting) keeps a group together.
`cflow-jax COMMAND --help` gives each command's options and defaults.
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import sys
from pathlib import Path

from cflow_jax.monitor.defaults import DEFAULT_CROSS_FIT_SET, IN_SAMPLE_SET
from cflow_jax.monitor.feature_sets import FEATURE_SETS as _FEATURE_SETS

# The model kinds of cflow_jax.experiments.models, written out so that parsing the command
# line imports nothing heavy (tests check that the two lists agree).
MODEL_KINDS = {
    "hmm": "Gaussian HMM, full covariances: closed-form EM, the fastest; the one to monitor with",
    "cflow": "C-FlowHMM: one RealNVP flow conditioned on the state, its capacity chosen on held-out "
             "demonstrations (about 10x the Gaussian HMM's fit time); for densities",
    "cflow-fixed": "C-FlowHMM at its config's own capacity (no search)",
    "cflow-thesis": "the thesis' C-FlowHMM: standard-normal base, fixed capacity",
    "cflow-mix": "C-FlowHMM with a 2-component Gaussian-mixture base per state (two clusters in one state)",
    "genhmm-2": "GenHMM baseline: a mixture of 2 unconditional RealNVP flows per state",
    "genhmm-5": "GenHMM baseline: a mixture of 5 flows per state",
}
DEFAULT_KIND = "hmm"
WHICH_KIND = (
    "Which kind: hmm (the default) to monitor executions: on LASA the C-FlowHMM ties it on every "
    "near-miss family measured, at about 10x the cost; cflow when the density of new demonstrations "
    "itself matters (it scored +0.20 nats per keyframe above the Gaussian HMM on held-out demos "
    "of 10 shapes with 2 demos each) or demonstrations are many."
)
REFERENCE_KINDS = ("hmmlearn", "knn-dtw", "kernel-ridge")
# The near-miss families of cflow_jax.data.near_miss, likewise (a test checks they agree).
NEAR_MISS_FAMILIES = ("truncation", "end_offset", "detour", "time_warp")
FEATURE_SETS = tuple(_FEATURE_SETS)  # cflow_jax.monitor.feature_sets: no jax


def _embedded_example():
    """Reach demonstrations through four waypoints (D = 2)."""
    import numpy as np

    rng = np.random.default_rng(0)
    stages = np.array([[0.0, 0.0], [1.0, 2.0], [3.0, 2.5], [4.0, 0.5]])
    seqs = []
    for _ in range(12):
        n = rng.integers(5, 9)
        t = np.linspace(0, len(stages) - 1, n)
        path = np.stack([np.interp(t, np.arange(len(stages)), stages[:, j]) for j in range(2)], 1)
        seqs.append(path + rng.normal(scale=0.15, size=path.shape))
    return seqs


def _demo(args) -> int:
    import cflow_jax as cj

    demos = cj.Demos.from_sequences(_embedded_example())
    model = cj.fit(cj.GaussianHMMConfig(num_states=4), demos, key=0)
    print(f"Gaussian HMM, K=4, fitted on {len(demos)} embedded demonstrations: "
          f"{int(model.info.iterations)} EM iterations, converged={bool(model.info.converged)}")
    _print_scores(model, demos, list(range(len(demos))))
    return 0


def _print_scores(model, demos, demo_ids, csv_path=None, monitor=None) -> None:
    import numpy as np

    import cflow_jax as cj

    ll = np.asarray(cj.log_likelihood(model, demos))
    term = np.asarray(cj.terminal_probability(model, demos))
    paths = np.asarray(cj.viterbi(model, demos))
    lengths = np.asarray(demos.lengths)
    margin = None if monitor is None else np.asarray(monitor.decision_function(demos), np.float64)
    proba = None if monitor is None else np.asarray(monitor.probability(margin), np.float64)
    rows = []
    width = max(7, *(len(str(i)) for i in demo_ids))
    verdict_head = "" if margin is None else f" {'verdict':>8} {'p_success':>9} {'margin':>8}"
    print(f"{'demo_id':>{width}} {'T':>3} {'loglik':>10} {'loglik/kf':>10} {'terminal':>9}{verdict_head}  viterbi")
    for r, demo_id in enumerate(demo_ids):
        path = " ".join(str(s) for s in paths[r, : lengths[r]])
        verdict = "" if margin is None else f" {'success' if proba[r] >= 0.5 else 'failure':>8} {proba[r]:>9.3f} {margin[r]:>8.3f}"
        print(f"{demo_id!s:>{width}} {lengths[r]:>3} {ll[r]:>10.3f} {ll[r] / lengths[r]:>10.3f} {term[r]:>9.3f}{verdict}  {path}")
        extra = () if margin is None else (bool(proba[r] >= 0.5), proba[r], margin[r])
        rows.append((demo_id, lengths[r], ll[r], ll[r] / lengths[r], term[r], *extra, path))
    if csv_path:
        import csv

        with open(csv_path, "w", newline="") as f:
            w = csv.writer(f)
            extra = [] if margin is None else ["success", "p_success", "margin"]
            w.writerow(["demo_id", "length", "log_likelihood", "log_likelihood_per_keyframe", "terminal_probability", *extra, "viterbi"])
            w.writerows(rows)
        print(f"scores written to {csv_path}")


def _fit(args) -> int:
    import numpy as np

    from cflow_jax.cli.files import check_out, read_table, success_labels

    check_out(args.out, args.overwrite)
    table = read_table(args.data)  # checked without jax
    keep = None
    if table.labels is not None:
        success = success_labels(table.labels, args.data)
        if not success.any():
            raise SystemExit(f"error: {args.data} has a label column but no sequence with label 1 (success) to fit on")
        keep = np.flatnonzero(success)
        print(f"{args.data} is labelled: fitting on its {int(success.sum())} successes (label 1); "
              f"{int((~success).sum())} failures (label 0) left out")

    import cflow_jax as cj
    from cflow_jax.experiments.models import model_config

    # The demos carry their demonstration ids (the group column, else each demo_id): a flow
    # that chooses its capacity holds out whole demonstrations.
    demos = table.demos if keep is None else table.demos[keep]
    cfg = model_config(args.model, args.num_states)
    if args.max_iters:
        cfg = cfg.replace(max_iters=args.max_iters)
    try:
        # A progress bar's host callback keeps jax from caching the EM program across runs.
        model = cj.fit(cfg, demos, key=args.seed, progress=args.progress)
        cj.save(model, args.out, overwrite=args.overwrite)
    except (FileExistsError, ValueError) as e:
        raise SystemExit(f"error: {e}") from None
    print(f"{args.model} with K={args.num_states} fitted on {len(demos)} demos in {int(model.info.iterations)} EM iterations "
          f"({'criterion met' if bool(model.info.converged) else 'iteration cap reached'}); saved to {args.out}")
    selection = getattr(model.info, "capacity", None)
    if selection is not None:
        print(selection.describe())
    return 0


def _load(path):
    import cflow_jax as cj

    try:
        return cj.load(path)
    except (FileNotFoundError, ValueError) as e:
        raise SystemExit(f"error: {e}") from None


def _load_model(path, option: str = "--model"):
    """The goal model saved at path (a SystemExit that says which command takes anything else)."""
    from cflow_jax.model.hmm import HMM

    model = _load(path)
    if not isinstance(model, HMM):
        raise SystemExit(f"error: {option} {path} holds a {type(model).__name__}, not a goal model saved by cflow-jax fit; "
                         "a saved monitor goes to --monitor (cflow-jax score --monitor DIR, cflow-jax monitor --monitor DIR --stream)")
    return model


def _load_monitor(path):
    """The Monitor saved at path (a SystemExit that says what to pass for anything else)."""
    from cflow_jax.monitor.fitted import Monitor

    monitor = _load(path)
    if not isinstance(monitor, Monitor):
        raise SystemExit(f"error: --monitor {path} holds a {type(monitor).__name__}, not a monitor saved by cflow-jax monitor --save; "
                         "a goal model goes to --model (cflow-jax score --model DIR, cflow-jax monitor --model DIR ...)")
    return monitor


def _score(args) -> int:
    from cflow_jax.cli.files import check_checkpoint, read_table

    if (args.model is None) == (args.monitor is None):
        raise SystemExit("error: score takes --model (a goal model) or --monitor (a saved monitor), one of them")
    table = read_table(args.data)
    check_checkpoint(args.model or args.monitor, "--model" if args.model else "--monitor")
    monitor = None
    if args.monitor:
        monitor = _load_monitor(args.monitor)
        model = monitor.model
    else:
        model = _load_model(args.model)
    try:
        _print_scores(model, table.demos, table.demo_ids.tolist(), args.csv, monitor)
    except ValueError as e:
        raise SystemExit(f"error: {e}") from None
    return 0


def _monitor(args) -> int:
    from cflow_jax.cli.files import check_checkpoint

    if args.stream:
        if args.monitor is None:
            raise SystemExit("error: --stream needs --monitor DIR, a monitor saved by cflow-jax monitor --save")
        check_checkpoint(args.monitor)
        from cflow_jax.cli.stream import run_stream

        return run_stream(_load_monitor(args.monitor))
    if args.model is None or args.test is None:
        raise SystemExit("error: monitor needs --model MODEL_DIR and --test FILE (or --monitor DIR --stream)")
    from cflow_jax.cli.monitor import run_monitor

    check_checkpoint(args.model)
    return run_monitor(args, functools.partial(_load_model, args.model))


def _experiment(args) -> int:
    from cflow_jax.experiments import monitoring, transfer
    from cflow_jax.experiments.monitoring_report import OVERVIEW_FIGURE
    from cflow_jax.experiments.store import ProtocolMismatchError

    out = Path(args.out or f"results/{args.name}")
    if args.name == "transfer":
        protocol = transfer.FULL_TRANSFER_PROTOCOL if args.full else transfer.TransferProtocol()
        changes = {}
        if args.repeats:
            changes["repeats"] = args.repeats
        if args.num_states:
            if len(args.num_states) != 1:
                raise SystemExit("error: transfer takes one --num-states value (the K of every source and target model)")
            changes["num_states"] = args.num_states[0]
        if args.pairs:
            changes["pairs"] = tuple(tuple(p.split(":")) for p in args.pairs)
        if args.train_demos is not None:
            raise SystemExit("error: transfer sets its target's training demos with --target-demos")
        if args.one_at_a_time:
            raise SystemExit("error: --one-at-a-time is for monitoring and multi-object")
        if args.target_demos:
            changes["target_demos"] = tuple(args.target_demos)
        if args.models:
            changes["models"] = tuple(args.models)
        if args.families:
            if len(args.families) != 1:
                raise SystemExit("error: transfer takes one --families value (the near-miss family of every monitor's negatives)")
            changes["near_miss"] = args.families[0]
        if args.feature_set:
            changes["feature_set"] = args.feature_set
        run = transfer.run
    else:
        if args.name == "monitoring":
            protocol = monitoring.FULL_PROTOCOL if args.full else monitoring.MonitoringProtocol()
        else:
            protocol = monitoring.MULTI_OBJECT_FULL_PROTOCOL if args.full else monitoring.MULTI_OBJECT_PROTOCOL
        changes = {}
        if args.shapes:
            changes["shapes"] = tuple(tuple(s.split("+")) if "+" in s else s for s in args.shapes)
        if args.models:
            changes["models"] = tuple(args.models)
        if args.num_states:
            changes["num_states"] = tuple(args.num_states)
        if args.repeats:
            changes["repeats"] = args.repeats
        if args.no_cross_fit:
            changes["cross_fit"] = False
        if args.families:
            changes["near_miss_families"] = tuple(args.families)
        if args.feature_set:
            changes["feature_set"] = args.feature_set
        if args.train_demos is not None:
            changes["train_fraction"] = monitoring.train_demos(args.train_demos)
        run = functools.partial(monitoring.run, name=args.name, side_by_side=not args.one_at_a_time)
    try:
        protocol = dataclasses.replace(protocol, **changes)
    except ValueError as e:
        raise SystemExit(f"error: {e}") from None
    try:
        summary = run(protocol, out, resume=args.resume)
    except ProtocolMismatchError as e:
        raise SystemExit(f"error: {e}") from None
    figure = out / OVERVIEW_FIGURE
    if figure.exists():
        print(f"figure: {figure}")
    print((out / "table.md").read_text())
    print(f"finished in {summary['seconds']:.0f} s; results, table and plots in {out}/")
    return 0


class _HelpFormatter(argparse.RawDescriptionHelpFormatter):
    """Keeps the descriptions' line breaks and ends every option's help with its default
    (options whose default is None or False say in words what happens)."""

    def _get_help_string(self, action):
        text = action.help or ""
        if "%(default)" in text or not action.option_strings or any(action.default is v for v in (None, False, argparse.SUPPRESS)):
            return text
        return f"{text} (default: %(default)s)"


def _positive_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not an integer") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"{value} is not an integer >= 1")
    return value


def _wrapped(text: str, indent: str = "", first: str = "") -> str:
    import textwrap

    return textwrap.fill(text, width=100, initial_indent=first or indent, subsequent_indent=indent, break_on_hyphens=False)


def _kinds_help() -> str:
    width = max(map(len, MODEL_KINDS))
    lines = [_wrapped(text, " " * (width + 4), f"  {kind:<{width}}  ") for kind, text in MODEL_KINDS.items()]
    return "model kinds (--model):\n" + "\n".join(lines) + "\n\n" + _wrapped(WHICH_KIND)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="cflow-jax", description=__doc__, formatter_class=_HelpFormatter)
    sub = parser.add_subparsers(dest="command", required=True)

    def command(name, **kwargs):
        return sub.add_parser(name, formatter_class=_HelpFormatter, **kwargs)

    p = command("demo", help="fit a Gaussian HMM on an embedded example and print its scores",
                description=_wrapped("Fits a Gaussian HMM (K = 4) on 12 embedded 2-D reach demonstrations and prints "
                                     "each one's scores: a check that the install works, in seconds."))
    p.set_defaults(func=_demo)

    p = command("experiment", help="thesis experiments on the LASA handwriting demonstrations", epilog=_kinds_help(),
                description=_wrapped("Runs one of the thesis' experiments on LASA keyframe demonstrations (every model "
                                     "kind on the same splits, with the baselines a user would pick instead) and writes "
                                     "results.jsonl, results.json, table.md and figures to --out; --resume continues."))
    p.add_argument("name", choices=("monitoring", "multi-object", "transfer"),
                   help="monitoring (thesis 5.8.2), multi-object (5.8.3: two objects pooled) or transfer (5.8.4)")
    p.add_argument("--full", action="store_true", help="the thesis-sized protocol (K = 3..9, 5 repeats, more shapes)")
    p.add_argument("--out", help="output folder (default results/NAME)")
    p.add_argument("--resume", action="store_true", help="continue an interrupted run, skipping finished work")
    p.add_argument("--shapes", nargs="+", help="LASA shapes; pool several as A+B")
    p.add_argument("--models", nargs="+", metavar="KIND",
                   help=f"monitoring: model kinds among {', '.join((*MODEL_KINDS, *REFERENCE_KINDS))} (knn-dtw: 1-NN with "
                   "dynamic time warping on the labelled training executions; kernel-ridge: MiniRocket-style random "
                   "convolution kernels with a ridge classifier; neither fits a goal model); transfer: rows of "
                   "the table, e.g. 'state traversal' 'hmm target only' (default: the protocol's)")
    p.add_argument("--num-states", nargs="+", type=_positive_int, help="values of K")
    p.add_argument("--repeats", type=_positive_int, help="random splits per shape (default: the protocol's)")
    p.add_argument("--no-cross-fit", action="store_true", help="skip the cross-fitted monitors")
    p.add_argument("--one-at-a-time", action="store_true",
                   help="monitoring: run one unit at a time (default: the model kinds side by side, one per core; same numbers)")
    p.add_argument("--feature-set", choices=FEATURE_SETS + ("auto",),
                   help=f"monitoring and transfer: the features of every monitor of the tables (default: '{IN_SAMPLE_SET}', the "
                   f"thesis' two, so that the tables compare with the thesis; '{DEFAULT_CROSS_FIT_SET}' is the default of a "
                   "cross-fitted cj.fit_monitor and of cflow-jax monitor), or (monitoring only) 'auto' (each cross-fitted "
                   "monitor chooses its set on out-of-fold training features)")
    p.add_argument("--families", nargs="+", choices=NEAR_MISS_FAMILIES, metavar="FAMILY",
                   help=f"monitoring: near-miss families to report (default all: {' '.join(NEAR_MISS_FAMILIES)}); "
                   "transfer: the one family of the monitors' negatives (default truncation)")
    p.add_argument("--pairs", nargs="+", help="transfer: SOURCE:TARGET shape pairs")
    p.add_argument("--target-demos", nargs="+", type=_positive_int, help="transfer: numbers of target training demos (default 1 2 3)")
    p.add_argument("--train-demos", type=_positive_int, metavar="N",
                   help="monitoring, multi-object: training demos per shape, 1 to 6 of its 7, 2 or more when cross-fitting "
                   "(default 2, the thesis' 30 %%)")
    p.set_defaults(func=_experiment)

    p = command("fit", help="fit a model on demos in a .npz or .csv file and save it", epilog=_kinds_help(),
                description=_wrapped("Fits a goal model on the demos of a file (in a labelled file, its successes) and "
                                     "saves it. A flow that chooses its capacity holds out whole demonstrations (the "
                                     "group column, else each demo_id)."))
    p.add_argument("--data", required=True, help="demos; in a labelled file only the label 1 (success) rows are used")
    p.add_argument("--model", default=DEFAULT_KIND, choices=tuple(MODEL_KINDS), help="the model kind, see below")
    p.add_argument("--num-states", type=_positive_int, default=5, help="hidden states K")
    p.add_argument("--max-iters", type=_positive_int, help="cap on EM iterations (default: the kind's own)")
    p.add_argument("--seed", type=int, default=0, help="the fit's key (kept in the checkpoint: monitor refits with it)")
    p.add_argument("--out", required=True, help="checkpoint directory (checked before fitting)")
    p.add_argument("--overwrite", action="store_true", help="replace an existing checkpoint at --out")
    p.add_argument("--progress", action="store_true",
                   help="a progress bar of EM iterations (its program is not kept in the compilation cache)")
    p.set_defaults(func=_fit)

    p = command("score", help="log-likelihood, terminal probability and Viterbi path of each demo",
                description=_wrapped("Scores the demos of a file with a saved goal model (--model) or a saved monitor "
                                     "(--monitor, which adds each demo's verdict, p(success) and margin): log-likelihood, "
                                     "per keyframe, terminal probability and the Viterbi path."))
    p.add_argument("--model", help="checkpoint of the goal model (cflow-jax fit)")
    p.add_argument("--monitor", help="a saved monitor (cflow-jax monitor --save): scores with its model and adds its verdict")
    p.add_argument("--data", required=True, help="demos to score (.csv or .npz, the model's feature columns)")
    p.add_argument("--csv", help="also write the scores to this CSV file")
    p.set_defaults(func=_score)

    p = command(
        "monitor",
        help="fit a success monitor (cross-fitted by default) and classify test demos",
        description=_wrapped(
            "Fits a success / failure monitor on the model's features of training successes and failures, "
            "cross-fitted by default: each training demonstration (its group column, else its demo_id) is scored by a "
            "model refitted without it, with the key the model was fitted with. Then classifies the test demos, "
            "printing every feature the verdict is made on, and, if they are labelled, the macro-F1."),
    )
    p.add_argument("--model", help="checkpoint of the goal model (cflow-jax fit)")
    p.add_argument("--monitor", help="with --stream: a saved monitor (cflow-jax monitor --save)")
    p.add_argument("--stream", action="store_true",
                   help="judge keyframes piped to stdin one by one (CSV values per line, a blank line ends an execution); "
                   "one JSON line per keyframe: p_success, alarm, belief")
    p.add_argument("--train", help="one labelled file: label 1 = successes (positives), 0 = failures (negatives)")
    p.add_argument("--positives", help="successful training demos (instead of --train)")
    p.add_argument("--negatives", help="failed training demos, or 'reversed' for the reversed positives")
    p.add_argument("--features", choices=("2d", "1d"), default="2d",
                   help="2d: logistic regression on every feature of the set; 1d: a threshold on the thesis score")
    p.add_argument("--feature-set", choices=FEATURE_SETS + ("auto",),
                   help="monitoring features: the thesis' two, 'predictive' (+3 that localise a deviation), "
                   "'goal' (+ the goal log-likelihood of the last keyframe), 'goal_dims' (+ the same by "
                   "dimension), 'all', 'path' (+ where the execution leaves the success path and the goal under the model's own "
                   "density), 'contrast' (+ the log-likelihood ratio against a model of the negatives), 'dtw' (+ the time-warped "
                   "distances to the training successes and failures), 'every', or 'auto' ('contrast' unless another set "
                   "is clearly better on cross-fitted folds); "
                   f"default: '{DEFAULT_CROSS_FIT_SET}' when cross-fitted with --features 2d, else '{IN_SAMPLE_SET}'")
    p.add_argument("--no-cross-fit", action="store_true", help="fit the classifier on in-sample features")
    p.add_argument("--num-folds", type=_positive_int, help="cross-fit folds (default: leave one demonstration out)")
    p.add_argument("--seed", type=int,
                   help="key of the cross-fit refits (default: the seed the model was fitted with, kept in its checkpoint)")
    p.add_argument("--test", help="demos to classify (labels in the file, if any, give the F1)")
    p.add_argument("--save", help="save the fitted monitor (with its model and fold models) here, for score --monitor")
    p.add_argument("--overwrite", action="store_true", help="replace an existing monitor checkpoint at --save")
    p.set_defaults(func=_monitor)
    return parser


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    return args.func(args)
