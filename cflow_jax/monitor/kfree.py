"""A monitor that needs no choice of K: one cross-fitted monitor per number of hidden states.

From a ``cj.sweep`` result (or a {K: model} mapping), every K gets its own monitor
(``fit_monitor``; with ``groups``, cross-fitted on fold models of that K), and

``combine="ensemble"``  the decision is the mean of the members' calibrated log-odds
                        (each member's Platt-scaled decision; before the probability existed,
                        the mean of their raw decisions, which the figures below measured);
``combine="select"``    the member with the best cross-fitted training macro-F1
                        (ties: the smallest K) decides alone;
``combine="auto"``      (default) "ensemble", except "select" for flows fitted at a fixed
                        capacity (``capacity="fixed"``; a flow that chose its capacity,
                        the default, gets the ensemble).

With a sweep, the fold models of every K come from one sweep per fold (``cj.sweep`` over
the fold's training positives: one compiled program per fold, not one fit per (fold, K)),
each member with the seed chosen for that K.

Measured (``benchmarks/monitor_heldout.py --part kfree``, held-out LASA near-misses, K = 3..7,
cross-fitted "2d" thesis monitors): Gaussian HMM (18 units) ensemble 0.668, select 0.641,
the best single K (K=5, chosen on the test labels) 0.671 macro-F1; C-FlowHMM (6 units)
ensemble 0.562, select 0.630, best single K 0.623 (shapes CShape, Sine, NShape). Checked on
shapes those figures never saw (Sshape, WShape, Zshape, PShape, Khamesh x 3 families, 15
units): Gaussian HMM ensemble 0.676, select 0.676, best K 0.683; C-FlowHMM ensemble 0.607,
select 0.644, best K 0.670 (predictive features: Gaussian 0.667 / 0.662 / 0.666, C-FlowHMM
0.644 / 0.678 / 0.668). On both sets the ensemble is the better rule for the Gaussian HMM and
"select" for the fixed-capacity C-FlowHMM, whose decisions at the poorer K drag an average
down. For the C-FlowHMM that chooses its capacity (the default; with the default "auto"
feature sets), on 36 (shape, repeat) units x 4 near-miss families of shapes the rule had not
seen (the monitoring experiment's sets A and B, K = 3, 5, 7, fold-model monitors): ensemble -
select +0.010 +- 0.011 macro-F1 (Gaussian HMM -0.000 +- 0.009); the sign, fixed beforehand as
the rule, gives it the ensemble. Hence "auto".
"""

from __future__ import annotations

from typing import Any, Mapping

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from cflow_jax.monitor import crossfit
from cflow_jax.emissions.gaussian import GaussianHMMConfig
from cflow_jax.data.validation import as_demos
from cflow_jax.model.hmm import HMM
from cflow_jax.monitor.fitted import Monitor
from cflow_jax.monitor.alarm import ALARM_MARGIN
from cflow_jax.monitor.anchor import ANCHOR_ALPHA
from cflow_jax.monitor.classifier import DEFAULT_L2
from cflow_jax.monitor.one_model import _auto_cross_fit, fit_model_monitor

Array = jax.Array

__all__ = ["KFreeMonitor", "fit_kfree_monitor", "is_model_collection"]

COMBINE = ("ensemble", "select")
AUTO = "auto"


def default_combine(model) -> str:
    """The rule ``combine="auto"`` gives a member: "select" for a flow fitted at a fixed capacity
    (``info.capacity`` None), else "ensemble" (Gaussian HMMs, flows that chose their capacity)."""
    if isinstance(model.config, GaussianHMMConfig):
        return "ensemble"
    return "select" if getattr(model.info, "capacity", None) is None else "ensemble"


@struct.dataclass
class KFreeMonitor:
    """Monitors over several K and how their verdicts combine.

    members: tuple of Monitors, one per K (each bound to its model).
    num_states: tuple of the members' K.
    combine: "ensemble" (mean decision of all members) or "select" (``chosen`` decides).
    chosen: the K of the member with the best cross-fitted training macro-F1.
    train_macro_f1: tuple, each member's training macro-F1 (on out-of-fold features when
        cross-fitted).
    """

    members: tuple
    num_states: tuple = struct.field(pytree_node=False)
    combine: str = struct.field(pytree_node=False, default="ensemble")
    chosen: int = struct.field(pytree_node=False, default=-1)
    train_macro_f1: tuple = struct.field(pytree_node=False, default=())

    def member(self, num_states: int) -> Monitor:
        """The monitor of one K."""
        if num_states not in self.num_states:
            raise ValueError(f"num_states={num_states} is not a member; members have K in {list(self.num_states)}")
        return self.members[self.num_states.index(num_states)]

    def member_decisions(self, demos) -> Array:
        """Each member's calibrated log-odds of success, proba_slope * decision + proba_intercept
        (``Monitor.probability``'s argument: one scale for every K). -> (len(num_states), R)."""
        return jnp.stack([m.log_odds(m.decision_function(demos)) for m in self.members])

    def decision_function(self, demos) -> np.ndarray:
        """-> (R,) float64 numpy; >= 0 means success. "ensemble": the mean of the members' log-odds;
        "select": the chosen member's decision."""
        if self.combine == "select":
            return self.member(self.chosen).decision_function(demos)
        return np.asarray(jnp.mean(self.member_decisions(demos), axis=0), np.float64)

    def predict_proba(self, demos) -> np.ndarray:
        """p(success) -> (R,) float64 numpy: sigmoid of the ensemble's mean log-odds, or the chosen member's probability."""
        if self.combine == "select":
            return self.member(self.chosen).predict_proba(demos)
        return 1.0 / (1.0 + np.exp(-self.decision_function(demos)))

    def predict(self, demos) -> np.ndarray:
        """-> (R,) bool numpy, True = success: ``predict_proba >= 0.5``."""
        return self.predict_proba(demos) >= 0.5


def is_model_collection(obj) -> bool:
    from cflow_jax.fitting.sweep import SweepResult

    return isinstance(obj, (SweepResult, Mapping)) or (isinstance(obj, (list, tuple)) and len(obj) > 0 and all(isinstance(m, HMM) for m in obj))


def _members(models, seeds) -> tuple[dict, dict]:
    """{K: model} and {K: seed} from a sweep result or a collection of models."""
    from cflow_jax.fitting.sweep import SweepResult

    if isinstance(models, SweepResult):
        train = np.asarray(models.train_log_likelihood, np.float64)
        chosen = {}
        for i, k in enumerate(models.num_states):
            if seeds is None:
                scores = np.where(np.isfinite(train[i]), train[i], -np.inf)
                chosen[k] = models.seeds[int(np.argmax(scores))]
            else:
                chosen[k] = seeds[k] if isinstance(seeds, Mapping) else int(seeds)
        return {k: models.model(k, s) for k, s in chosen.items()}, chosen
    items = models.items() if isinstance(models, Mapping) else ((m.num_states, m) for m in models)
    out = {}
    for k, m in items:
        if not isinstance(m, HMM):
            raise ValueError(f"every member must be a fitted HMM; the one for K={k} is {type(m).__name__}")
        if int(k) in out:
            raise ValueError(f"two models with K={k}: pass one model per number of states")
        out[int(k)] = m
    if seeds is not None:
        raise ValueError("seeds is only used with a cj.sweep result")
    return out, {k: 0 for k in out}


def fit_kfree_monitor(
    models,
    positives,
    negatives="reversed",
    features: str = "2d",
    groups=None,
    combine: str = AUTO,
    seeds=None,
    num_folds: int | None = None,
    l2: float = DEFAULT_L2,
    feature_set: str | None = None,
    predict_with: str = "folds",
    alarm_margin: float = ALARM_MARGIN,
    cross_fit: bool | str = "auto",
    anchor_alpha: float | None = ANCHOR_ALPHA,
    progress: bool = False,
) -> KFreeMonitor:
    """Fits one monitor per K and combines them (module docstring).

    models: a ``cj.sweep`` result fitted on ``positives``, or a {K: model} dict / a list of
        models with distinct K.
    seeds: with a sweep, the seed used for each K: an int, a {K: seed} dict, or None (the
        seed with the best training log-likelihood for that K). Fold models of K are
        refitted with PRNGKey(seed of K), as the member itself was.
    combine: "ensemble", "select" or "auto" (``default_combine`` of the members' kind).
    The other arguments are those of ``fit_monitor``; with ``groups`` every member is
    cross-fitted on the same folds (progress: a bar over each member's folds).
    """
    from cflow_jax.fitting.sweep import SweepResult, sweep

    if combine not in COMBINE + (AUTO,):
        raise ValueError(f"combine must be one of {COMBINE + (AUTO,)}; got {combine!r}")
    if not is_model_collection(models) or len(models.num_states if isinstance(models, SweepResult) else models) == 0:
        raise ValueError("models must be a cj.sweep result, a non-empty {K: model} dict or a list of models")
    by_k, seed_of = _members(models, seeds)
    if combine == AUTO:
        combine = default_combine(next(iter(by_k.values())))
    positives = as_demos(positives)
    if groups is None:
        groups = crossfit.groups_from_ids(positives, negatives)
    if cross_fit == "auto":
        cross_fit = _auto_cross_fit(groups)
    fold_models = {}
    if cross_fit and isinstance(models, SweepResult):
        reversed_mode = isinstance(negatives, str)
        num_neg = len(positives) if reversed_mode else len(as_demos(negatives))
        pos_ids, _ = crossfit.resolve_groups(groups, len(positives), num_neg, reversed_mode)
        fold_of_id = crossfit.fold_assignment(pos_ids, num_folds)
        pos_fold = np.array([fold_of_id[i.item()] for i in pos_ids])
        for fold in range(max(fold_of_id.values()) + 1):
            train = positives[np.flatnonzero(pos_fold != fold)]
            fold_models[fold] = sweep(models.config, train, num_states=models.num_states, seeds=sorted(set(seed_of.values())))

    members, f1 = [], []
    for k in sorted(by_k):
        fitter = None
        if fold_models:
            fitter = lambda fold, train, k=k: fold_models[fold].model(k, seed_of[k])  # noqa: E731
        mon = fit_model_monitor(
            by_k[k], positives, negatives, features=features, cross_fit=cross_fit, groups=groups,
            num_folds=num_folds, key=jax.random.PRNGKey(seed_of[k]), refit_config=None, l2=l2, feature_set=feature_set,
            predict_with=predict_with, alarm_margin=alarm_margin, fold_fitter=fitter, anchor_alpha=anchor_alpha,
            progress=progress,
        )
        members.append(mon)
        f1.append(float(mon.info.train_macro_f1))
    ks = tuple(sorted(by_k))
    chosen = ks[int(np.argmax(np.asarray(f1) >= max(f1) - 1e-12))]
    return KFreeMonitor(members=tuple(members), num_states=ks, combine=combine, chosen=chosen, train_macro_f1=tuple(f1))
