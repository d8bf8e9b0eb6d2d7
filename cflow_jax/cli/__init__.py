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

import dataclasses
import functools
from pathlib import Path

from cflow_jax.cli.parser import (  # noqa: F401 (re-exported: the kinds and sets the command names)
    DEFAULT_KIND,
    FEATURE_SETS,
    MODEL_KINDS,
    NEAR_MISS_FAMILIES,
    REFERENCE_KINDS,
    WHICH_KIND,
    build_parser,
)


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
        from cflow_jax.cli.stream import online_selector, run_bag_replay, run_stream

        if args.bag is None:
            return run_stream(_load_monitor(args.monitor))
        if args.topic is None:
            raise SystemExit("error: --bag needs --topic, the topic to replay")
        from cflow_jax.data.keyframes import DEFAULT_KEYFRAME_METHOD

        keyframes = args.keyframes or DEFAULT_KEYFRAME_METHOD
        online_selector(keyframes)  # checked before the monitor loads
        fields = None if args.fields is None else [f.strip() for f in args.fields.split(",") if f.strip()]
        return run_bag_replay(_load_monitor(args.monitor), args.bag, args.topic, fields, keyframes)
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


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    commands = {"demo": _demo, "experiment": _experiment, "fit": _fit, "score": _score, "monitor": _monitor}
    return commands[args.command_name](args)
