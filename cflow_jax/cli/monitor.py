"""The ``cflow-jax monitor`` command: a cross-fitted success monitor from labelled files.

Training sequences come from one labelled file (``--train``: label 1 = success, 0 =
failure) or from ``--positives`` and ``--negatives`` (a file or "reversed"). By default the
monitor is cross-fitted: sequences are grouped by the file's ``group`` column or, without
one, by their ``demo_id``, and each group's features come from a model refitted without
it (``cj.fit_monitor(..., cross_fit=True)``), with the key the model was fitted with. The
test demos are printed with their demo_id, true label, verdict, margin (the monitor's
decision value, >= 0 = success) and, anchored, its p_value; ``--verbose`` adds every feature the
decision is made on, ``--csv`` writes them all (``test_columns``).
Every input file is read and checked before jax is imported.
"""

from __future__ import annotations

import textwrap

import numpy as np

from cflow_jax.cli.files import read_table, success_labels


def test_columns(ids, label, verdict, proba, margin, p_value=None, names=(), features=None) -> list[tuple[str, list[str]]]:
    """The table of the test demos: [(header, cells)], one row per demo; p_value (an anchored
    monitor's) and the named feature columns where given."""
    columns = [
        ("demo_id", ids),
        ("label", label),
        ("verdict", ["success" if v else "failure" for v in verdict]),
        ("p_success", [f"{p:.3f}" for p in proba]),
        ("margin", [f"{m:.3f}" for m in margin]),
    ]
    if p_value is not None:
        columns.append(("p_value", [f"{p:.3f}" for p in p_value]))
    return columns + [(name, [f"{v:.3f}" for v in features[:, j]]) for j, name in enumerate(names)]


def named_features(names, file_names) -> list[str]:
    """The monitor's feature names with a by-dimension column named after the file's feature column
    (``goal_log_likelihood_2`` -> ``goal_log_likelihood_z`` for a CSV whose third feature is ``z``)."""
    if file_names is None:
        return list(names)
    prefix = "goal_log_likelihood_"
    return [f"{prefix}{file_names[int(n[len(prefix):])]}" if n.startswith(prefix) and n[len(prefix):].isdigit() else n
            for n in names]


def say(text: str, width: int = 100) -> None:
    """Prints a line of prose wrapped to ``width`` characters (continuations indented)."""
    print(textwrap.fill(text, width, subsequent_indent="  ", break_long_words=False, break_on_hyphens=False))


def print_table(columns) -> None:
    """Right-aligned columns, each as wide as its widest cell (at least 7)."""
    widths = [max(7, len(head), *(len(c) for c in cells)) for head, cells in columns]
    print(" ".join(f"{head:>{w}}" for (head, _), w in zip(columns, widths)))
    for r in range(len(columns[0][1])):
        print(" ".join(f"{cells[r]:>{w}}" for (_, cells), w in zip(columns, widths)))


def write_table(columns, path) -> None:
    """The table as a CSV file, one row per demo."""
    import csv

    with open(path, "w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow([head for head, _ in columns])
        writer.writerows(zip(*(cells for _, cells in columns)))


def _groups(table) -> np.ndarray:
    return table.groups if table.groups is not None else table.demo_ids


def _training_sets(args):
    """(positives, negatives or "reversed", pos_groups, neg_groups or None, source description)."""
    if (args.train is None) == (args.positives is None):
        raise SystemExit("error: give the training demos either as --train LABELLED_FILE or as --positives FILE --negatives FILE|reversed")
    if args.train is not None:
        table = read_table(args.train)
        if table.labels is None:
            raise SystemExit(f"error: {args.train} has no label column: --train needs labels (1 = success, 0 = failure)")
        success = success_labels(table.labels, args.train)
        pos, groups = np.flatnonzero(success), _groups(table)
        if pos.size == 0:
            raise SystemExit(f"error: {args.train} has no sequence with label 1 (success)")
        if args.negatives == "reversed":
            return table.demos[pos], "reversed", groups[pos], None, f"{args.train} (label 1) vs reversed"
        if args.negatives is not None:
            raise SystemExit("error: with --train the negatives are the file's label 0 rows (or pass --negatives reversed)")
        neg = np.flatnonzero(~success)
        if neg.size == 0:
            raise SystemExit(f"error: {args.train} has no sequence with label 0 (failure): add failures or pass --negatives reversed")
        return table.demos[pos], table.demos[neg], groups[pos], groups[neg], f"{args.train} (label 1 vs 0)"
    if args.negatives is None:
        raise SystemExit("error: --positives needs --negatives FILE or --negatives reversed")
    positives = read_table(args.positives)
    if args.negatives == "reversed":
        return positives.demos, "reversed", _groups(positives), None, f"{args.positives} vs reversed"
    negatives = read_table(args.negatives)
    if negatives.groups is not None:
        neg_groups = negatives.groups
    else:  # ids of another file name other demonstrations: never held out with a positive
        neg_groups = np.array([f"{args.negatives}:{i}" for i in negatives.demo_ids.tolist()])
    return positives.demos, negatives.demos, _groups(positives), neg_groups, f"{args.positives} vs {args.negatives}"


def _input_files(args) -> list[str]:
    return [p for p in (args.train, args.positives, args.negatives, args.test) if p is not None and p != "reversed"]


def run_monitor(args, load_model) -> int:
    """The command; load_model() -> the goal model, called once every file has been checked."""
    import cflow_jax as cj

    if args.save:
        from cflow_jax.cli.files import check_out

        check_out(args.save, args.overwrite)  # before any work
    for path in _input_files(args):
        read_table(path)  # every file checked (and kept) before jax is imported
    positives, negatives, pos_groups, neg_groups, source = _training_sets(args)
    num_groups = len(np.unique(pos_groups))
    cross_fit = not args.no_cross_fit and num_groups >= 2
    if not args.no_cross_fit and not cross_fit:
        print("note: the positives form one demonstration group: the monitor is fitted in-sample (no cross-fitting)")
    test = read_table(args.test)
    truth = None if test.labels is None else success_labels(test.labels, args.test)
    model = load_model()
    train_file = args.train or args.positives
    for option, path, demos in (("--train" if args.train else "--positives", train_file, positives), ("--test", args.test, test.demos),
                                ("--negatives", args.negatives, None if isinstance(negatives, str) else negatives)):
        if demos is not None and demos.x.shape[-1] != model.num_features:  # before any fitting
            raise SystemExit(f"error: {option} {path} has {demos.x.shape[-1]} feature columns, the model {model.num_features}: "
                             "give files with the columns the model was fitted on")
    from cflow_jax.monitor.features import feature_names

    try:
        mon = cj.fit_monitor(
            model,
            positives,
            negatives,
            features=args.features,
            feature_set=args.feature_set,
            cross_fit=cross_fit,
            groups=(pos_groups, neg_groups) if cross_fit else None,
            num_folds=args.num_folds if cross_fit else None,
            key=args.seed,  # None: the key the model was fitted with
            progress=args.progress,
        )
        # What the monitor decides on (a cross-fitted one: its fold models' mean features).
        features = np.asarray(mon.scoring_features(test.demos), np.float64)
        margin = np.asarray(mon.decide(features), np.float64)
    except ValueError as e:
        raise SystemExit(f"error: {e}") from None
    proba = np.asarray(mon.probability(margin), np.float64)
    verdict = proba >= 0.5
    num_neg = len(positives) if isinstance(negatives, str) else len(negatives)
    mode = f"cross-fitted, {int(mon.info.num_refits)} refits over {num_groups} demonstration groups" if cross_fit else "in-sample"
    say(f"{args.features} monitor on the {mon.feature_set!r} features: {mode}")
    say(f"trained on {len(positives)} successes and {num_neg} failures of {source}")
    if mon.info.feature_scores is not None:
        say(f"evidence: {mon.feature_choice}")
    if mon.anchor is not None and float(mon.anchor.shift) > 0:
        say(f"verdict anchored on the successes: boundary moved up {float(mon.anchor.shift):.2f} to where at most "
            f"{mon.anchor.alpha:.0%} of new successful demonstrations fall (p_value below {mon.anchor.alpha:g})")
    if args.save:
        cj.save(mon, args.save, overwrite=args.overwrite)
        say(f"monitor saved to {args.save} (cflow-jax score --monitor {args.save} --data FILE)")

    ids = [str(i) for i in test.demo_ids.tolist()]
    label = ["-"] * len(ids) if truth is None else ["success" if t else "failure" for t in truth]
    from cflow_jax.monitor.anchor import anchor_p_values

    p_value = None if mon.anchor is None else np.asarray(anchor_p_values(mon.anchor, margin), np.float64)
    names = named_features(feature_names(mon.feature_set, model.num_features), test.feature_names)
    columns = test_columns(ids, label, verdict, proba, margin, p_value, names, features)
    if args.csv:
        write_table(columns, args.csv)
        print(f"the table with every feature written to {args.csv}")
    print_table(columns if args.verbose else columns[: len(columns) - len(names)])
    if truth is not None:
        wrong = int(np.sum(truth != verdict))
        print(f"{wrong} of {len(ids)} misclassified; macro-F1 against the file's labels: {cj.metrics.macro_f1(truth, verdict):.3f}")
    return 0
