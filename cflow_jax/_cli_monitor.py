"""The ``cflow-jax monitor`` command: a cross-fitted success monitor from labelled files.

Training sequences come from one labelled file (``--train``: label 1 = success, 0 =
failure) or from ``--positives`` and ``--negatives`` (a file or "reversed"). By default the
monitor is cross-fitted: sequences are grouped by the file's ``group`` column or, without
one, by their ``demo_id``, and each group's features come from a model refitted without
it (``cj.fit_monitor(..., cross_fit=True)``). The test demos are printed with their
demo_id, true label, verdict and margin (the monitor's decision value, >= 0 = success).
"""

from __future__ import annotations

import numpy as np

from cflow_jax._cli_files import read_table, success_labels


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


def run_monitor(args, model) -> int:
    import cflow_jax as cj

    if args.save:
        from cflow_jax._cli_files import check_out

        check_out(args.save, args.overwrite)  # before any work
    positives, negatives, pos_groups, neg_groups, source = _training_sets(args)
    num_groups = len(np.unique(pos_groups))
    cross_fit = not args.no_cross_fit and num_groups >= 2
    if not args.no_cross_fit and not cross_fit:
        print("note: the positives form one demonstration group: the monitor is fitted in-sample (no cross-fitting)")
    test = read_table(args.test)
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
            key=args.seed,
        )
        features = np.asarray(cj.monitor_features(model, test.demos), np.float64)
        # What the monitor decides (a cross-fitted one decides on its fold models' mean features).
        margin = np.asarray(mon.decision_function(test.demos), np.float64)
    except ValueError as e:
        raise SystemExit(f"error: {e}") from None
    proba = np.asarray(mon.probability(margin), np.float64)
    verdict = proba >= 0.5
    num_neg = len(positives) if isinstance(negatives, str) else len(negatives)
    mode = f"cross-fitted, {int(mon.info.num_refits)} refits over {num_groups} demonstration groups" if cross_fit else "in-sample"
    chosen = " (chosen on cross-fitted folds)" if mon.info.feature_scores is not None else ""
    print(f"{args.features} monitor on the {mon.feature_set!r} features{chosen} fitted on {len(positives)} successes and {num_neg} failures of {source}: {mode}")
    if args.save:
        cj.save(mon, args.save, overwrite=args.overwrite)
        print(f"monitor saved to {args.save} (cflow-jax score --monitor {args.save} --data FILE)")

    truth = None if test.labels is None else success_labels(test.labels, args.test)
    ids = [str(i) for i in test.demo_ids.tolist()]
    width = max(7, *(len(i) for i in ids))
    print(f"{'demo_id':>{width}} {'label':>8} {'verdict':>8} {'p_success':>9} {'margin':>8} {'loglik/kf':>10} {'log terminal':>13}")
    for r, demo_id in enumerate(ids):
        label = "-" if truth is None else ("success" if truth[r] else "failure")
        print(f"{demo_id:>{width}} {label:>8} {'success' if verdict[r] else 'failure':>8} {proba[r]:>9.3f} {margin[r]:>8.3f} "
              f"{features[r, 0]:>10.3f} {features[r, 1]:>13.3f}")
    if truth is not None:
        wrong = int(np.sum(truth != verdict))
        print(f"{wrong} of {len(ids)} misclassified; macro-F1 against the file's labels: {cj.metrics.macro_f1(truth, verdict):.3f}")
    return 0
