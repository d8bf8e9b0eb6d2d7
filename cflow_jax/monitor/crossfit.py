"""Cross-fitting a monitor: out-of-fold features from models refitted without each fold.

Features of the very demonstrations a flexible model was trained on are over-confident. The
training demos are split into folds by demonstration id; every fold's positives and
negatives are scored by a model refitted (same config, same key) on the positives of the
other folds. Those fold models are kept: a monitor that predicts with them sees at test
time the same kind of features it was trained on.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from cflow_jax._utils.progress import steps
from cflow_jax.data.validation import as_demos
from cflow_jax.fitting import subset_fits, training
from cflow_jax.monitor.dtw import pad_banks
from cflow_jax.monitor.features import fit_reference, needs_negative, numpy_features, uses_negatives

__all__ = ["CrossFit", "assign_folds", "check_ids", "cross_fit", "fit_negative_models", "fold_assignment", "groups_from_ids",
           "resolve_groups"]


class CrossFit(NamedTuple):
    """What cross-fitting produced.

    pos_features: (R_pos, F) out-of-fold features of the positives.
    neg_features: (R_neg, F) out-of-fold features of the negatives; NaN rows for negatives
        whose demo id no positive has (no fold held them out: every fold model is out of sample).
    pos_fold, neg_fold: (R_pos,), (R_neg,) int fold of each sequence (-1: none).
    models: tuple of the fold models (fold f trained without fold f's positives).
    reference: tuple of their References (None entries for a set without one).
    train_folds: tuple of (R_pos,) bool masks, the positives each fold model was trained on.
    """

    pos_features: np.ndarray
    neg_features: np.ndarray
    pos_fold: np.ndarray
    neg_fold: np.ndarray
    models: tuple
    reference: tuple
    train_folds: tuple


def check_ids(ids, num: int, name: str) -> np.ndarray:
    ids = np.asarray(ids)
    if ids.shape != (num,):
        raise ValueError(
            f"{name} must give one demonstration id per sequence, shape ({num},); got shape {ids.shape}: "
            "pass an array with the id of the demonstration every sequence was drawn from"
        )
    return ids


def groups_from_ids(positives, negatives) -> tuple | None:
    """(pos_ids, neg_ids) from the Demos' own ids (``Demos.ids``), or None when the positives carry none.

    negatives "reversed": (pos_ids, None). Negatives without ids count as demonstrations no
    positive has (never held out with one; every fold model scores them)."""
    pos_ids = getattr(positives, "ids", None)
    if pos_ids is None:
        return None
    if isinstance(negatives, str):
        return pos_ids, None
    negatives = as_demos(negatives)
    return pos_ids, _unmatched_ids(pos_ids, len(negatives)) if negatives.ids is None else negatives.ids


def _unmatched_ids(pos_ids: np.ndarray, num: int) -> np.ndarray:
    """num distinct ids that none of pos_ids equals."""
    if pos_ids.dtype.kind in "biuf":
        return np.max(pos_ids.astype(np.float64)) + 1 + np.arange(num)
    taken, prefix = {str(i) for i in pos_ids.tolist()}, "negative "
    while any(t.startswith(prefix) for t in taken):
        prefix = "_" + prefix
    return np.array([f"{prefix}{i}" for i in range(num)])


def resolve_groups(groups, num_pos: int, num_neg: int, reversed_mode: bool) -> tuple[np.ndarray, np.ndarray]:
    """(pos_ids, neg_ids) from ``groups``, checked."""
    if groups is None:
        raise ValueError(
            "cross_fit=True needs groups=(pos_ids, neg_ids): the demonstration id of every positive "
            "and every negative sequence, so that folds never split a demonstration"
        )
    if not isinstance(groups, (tuple, list)) or len(groups) != 2:
        raise ValueError("groups must be a pair (pos_ids, neg_ids)")
    pos_ids = check_ids(groups[0], num_pos, "groups[0] (pos_ids)")
    neg_raw = groups[1]
    if neg_raw is None:
        if not reversed_mode:
            raise ValueError("groups[1] (neg_ids) may be None only with negatives='reversed'")
        neg_raw = pos_ids
    return pos_ids, check_ids(neg_raw, num_neg, "groups[1] (neg_ids)")


def fold_assignment(pos_ids: np.ndarray, num_folds: int | None) -> dict:
    """Unique positive demo id -> fold index (round robin over the sorted ids)."""
    unique = np.unique(pos_ids)
    if unique.size < 2:
        raise ValueError(
            f"cross_fit=True needs positives from at least 2 distinct demonstration ids; got only "
            f"{unique.tolist()}: refitting without that demo would leave no training data "
            "(pass the ids of at least two demonstrations, or use cross_fit=False)"
        )
    if num_folds is None:
        num_folds = int(unique.size)
    if not isinstance(num_folds, (int, np.integer)) or not (2 <= num_folds <= unique.size):
        raise ValueError(f"num_folds must be an integer in 2..{unique.size} (the number of positive demo ids); got {num_folds!r}")
    return {u.item(): i % int(num_folds) for i, u in enumerate(unique)}


def assign_folds(pos_ids: np.ndarray, neg_ids: np.ndarray, num_folds: int | None,
                 fold_unmatched: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """(pos_fold (R_pos,), neg_fold (R_neg,)) int: every sequence's fold by its demonstration id
    (``fold_assignment``); -1 for a negative whose id no positive has (no fold holds it out).
    fold_unmatched: deal those negatives' own ids to the folds round robin instead (a negative
    model is trained on negatives, so each must be held out by one fold to be scored out of fold)."""
    fold_of_id = fold_assignment(np.asarray(pos_ids), num_folds)
    pos_fold = np.array([fold_of_id[i.item()] for i in np.asarray(pos_ids)])
    neg_fold = np.array([fold_of_id.get(i.item(), -1) for i in np.asarray(neg_ids)], dtype=int)
    if fold_unmatched and (neg_fold < 0).any():
        count = max(fold_of_id.values()) + 1
        unmatched = np.unique(np.asarray(neg_ids)[neg_fold < 0])
        extra = {u.item(): i % count for i, u in enumerate(unmatched)}
        neg_fold = np.array([f if f >= 0 else extra[i.item()] for f, i in zip(neg_fold, np.asarray(neg_ids))], dtype=int)
    return pos_fold, neg_fold


def fit_negative_models(config, negatives, pos_fold: np.ndarray | None, neg_fold: np.ndarray | None, key,
                        pad_to: tuple | None = None):
    """The negative models of a "contrast" monitor: models of ``config`` fitted on the negatives
    (``cj.fit``; a flow's config is the capacity level its goal model chose). pos_fold, neg_fold:
    (R_pos,), (R_neg,) every sequence's fold (``assign_folds`` with fold_unmatched=True; the
    positives' folds are the folds, some may hold out no negative), or None (no cross-fitting).
    Returns (the model of every negative, (F,) tuple of the models of the negatives outside each
    fold, or None). A fixed config's models are fitted together (``fitting.subset_fits``, the
    negatives padded to ``pad_to``, the positives' batch shape, where they fit in it); a
    config that chooses its capacity is left to the folds (``cross_fit`` fits each fold's with
    the level its fold model chose)."""
    subsets = [np.ones(len(negatives), bool)]
    if neg_fold is not None and not config.chooses_capacity:
        subsets += [neg_fold != f for f in range(int(pos_fold.max()) + 1)]
    for f, s in enumerate(subsets[1:]):
        if not s.any():
            raise ValueError(f"cross-fitting: refitting without fold {f} failed: {_NO_NEGATIVES}")
    if len(negatives) == 0:
        raise ValueError(_NO_NEGATIVES)
    models = subset_fits.fit_subsets(config, negatives, subsets, key, pad_to=pad_to)
    return models[0], (tuple(models[1:]) if len(models) > 1 else None)


_NO_NEGATIVES = ("the negative model needs training negatives: every negative is held out by this fold "
                 "(give negatives from two or more demonstrations)")


def cross_fit(positives, negatives, pos_fold: np.ndarray, neg_fold: np.ndarray, key, config, feature_set: str, fit_fold=None,
              negative_models=None, progress: bool = False) -> CrossFit:
    """Refits one model per fold and scores the held-out sequences with it.

    pos_fold, neg_fold: (R_pos,), (R_neg,) every sequence's fold (``assign_folds``; with a set
    that fits on negatives, ``uses_negatives``, fold_unmatched=True, so that every negative is
    scored out of fold).
    fit_fold: optional (fold index, training positives) -> model, in place of
    ``training.fit(config, train, key)`` (``cj.fit``) (e.g. one member of a sweep over the fold's positives).
    negative_models: a "contrast" set's per-fold negative models (``fit_negative_models``), or
    None to fit each fold's with its fold model's config.
    progress: a bar over the folds.
    """
    contrast = needs_negative(feature_set)
    num_folds = int(pos_fold.max()) + 1
    pos_f = neg_f = None
    models, references, train_folds = [], [], []
    with steps(num_folds, progress, desc="cross-fit folds") as bar:
        for fold in range(num_folds):
            held_pos = np.flatnonzero(pos_fold == fold)
            held_neg = np.flatnonzero(neg_fold == fold)
            in_train = pos_fold != fold
            train = positives[np.flatnonzero(in_train)]
            try:
                refit = training.fit(config, train, key) if fit_fold is None else fit_fold(fold, train)
                negative = None
                if contrast:
                    negative = negative_models[fold] if negative_models is not None else _fold_negative(refit.config, negatives, neg_fold != fold, key)
            except ValueError as e:
                raise ValueError(f"cross-fitting: refitting without fold {fold} failed: {e}") from e
            fold_negatives = negatives[np.flatnonzero(neg_fold != fold)] if uses_negatives(feature_set) and (neg_fold != fold).any() else None
            reference = fit_reference(refit, train, feature_set, negative_model=negative, negatives=fold_negatives)
            f_pos = numpy_features(refit, reference, positives[held_pos], feature_set)
            if pos_f is None:
                pos_f = np.full((len(positives), f_pos.shape[1]), np.nan)
                neg_f = np.full((len(negatives), f_pos.shape[1]), np.nan)
            pos_f[held_pos] = f_pos
            if held_neg.size:
                neg_f[held_neg] = numpy_features(refit, reference, negatives[held_neg], feature_set)
            models.append(refit)
            references.append(reference)
            train_folds.append(in_train)
            if bar is not None:
                bar.update(1)
    return CrossFit(pos_f, neg_f, pos_fold, neg_fold, tuple(models), tuple(_padded(references)), tuple(train_folds))


def _padded(references: list) -> list:
    """The fold References with their DTW banks padded to one shape, so that they stack (a stream
    steps every fold model in one vmapped program)."""
    if not references or references[0] is None:
        return references
    out = list(references)
    for name in ("successes", "failures"):
        banks = pad_banks([getattr(r, name) for r in out])
        out = [r.replace(**{name: b}) for r, b in zip(out, banks)]
    return out


def _fold_negative(config, negatives, subset: np.ndarray, key):
    if not subset.any():
        raise ValueError(_NO_NEGATIVES)
    return training.fit(config, negatives[np.flatnonzero(subset)], key)


def calibration_shift(model, reference, positives, cf: CrossFit, feature_set: str) -> np.ndarray:
    """(F,) mean of (full model's features - fold model's features) over every (positive, fold
    model trained on it) pair: how the two kinds of model differ on data both have seen."""
    full = numpy_features(model, reference, positives, feature_set)
    diffs = [
        full[m] - numpy_features(fm, fp, positives[np.flatnonzero(m)], feature_set)
        for fm, fp, m in zip(cf.models, cf.reference, cf.train_folds)
    ]
    return np.concatenate(diffs).mean(axis=0)


def score_unseen(neg_f, cf: CrossFit, negatives, model, reference, feature_set: str, predict_with: str, shift) -> None:
    """Fills the rows of negatives no fold held out (out of sample for every model) in place,
    as the monitor will score a new execution."""
    unseen = np.flatnonzero(cf.neg_fold < 0)
    if not unseen.size:
        return
    demos = negatives[unseen]
    if predict_with == "folds":
        neg_f[unseen] = np.mean([numpy_features(m, p, demos, feature_set) for m, p in zip(cf.models, cf.reference)], axis=0)
    else:
        neg_f[unseen] = numpy_features(model, reference, demos, feature_set) - (0.0 if shift is None else shift)
