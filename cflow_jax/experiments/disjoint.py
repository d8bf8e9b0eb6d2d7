"""The disjoint-cluster limitation (thesis 5.9, figures 5.10-5.13) and the mixture-base fix.

Toy data (``cflow_jax.data.toy``): left -> middle (top OR bottom cluster) -> right, 3 hidden
states, the two middle clusters share the state "middle". A C-FlowHMM whose state base is
unimodal maps a connected blob onto both middle clusters and leaves mass in the empty gap
between them; the thesis' remedies are more states (K = 4) or likelihood-guided sampling
(draw many sequences, keep the most likely ones). The mixture base
(``CFlowHMMConfig(base_components=M)``) lets the one middle state put its mass on two
disjoint modes.

``run_disjoint`` fits the models, samples them and returns, per variant:
  gap_fraction: fraction of ALL sampled keyframes inside ``TOY_GAP_REGION``;
  gap_fraction_middle: the same among keyframes emitted by the middle state(s) (the states
      whose samples have mean |x| < 1.5);
  held_out_ll_per_keyframe: sum of forward log-likelihoods of fresh toy sequences / their keyframes;
  off_cluster_fraction: fraction of sampled keyframes more than 3 std (0.9) from every true
      cluster centre (true data: exp(-4.5) = 1.1 %); catches a bridge of mass that curves
      around the gap box instead of through it;
  mean_dist_to_centre: mean distance of sampled keyframes to their nearest true cluster centre
      (true data: 0.3 sqrt(pi/2) = 0.376); well below it means the samples collapse onto the modes.

    python -m cflow_jax.experiments.disjoint --out results/disjoint.json
"""

from __future__ import annotations

import argparse
import json
import time
import warnings

import jax
import jax.numpy as jnp
import numpy as np

from cflow_jax.data.demos import Demos
from cflow_jax.data.toy import TOY_GAP_REGION, TOY_LEFT, TOY_MIDDLE_BOTTOM, TOY_MIDDLE_TOP, TOY_RIGHT, TOY_STD, gap_fraction, toy_clusters
from cflow_jax.data.validation import MoreStatesThanKeyframesWarning
from cflow_jax.emissions.flow import CFlowHMMConfig

__all__ = ["run_disjoint", "variant_configs", "marginal_log_density", "sample_metrics", "summary_rows", "to_json"]

CENTRES = np.array([TOY_LEFT, TOY_MIDDLE_TOP, TOY_MIDDLE_BOTTOM, TOY_RIGHT])
TRUE_MEAN_DIST = TOY_STD * float(np.sqrt(np.pi / 2))


def variant_configs(components: int = 2, base: str = "gaussian_init", **overrides) -> dict[str, CFlowHMMConfig]:
    """The three fitted models: unimodal K=3, unimodal K=4, mixture base K=3 (same flow otherwise).

    K=4 starts from k-means (one state per cluster): the default left-to-right "segments"
    start gives 3-keyframe sequences to only 3 of 4 states, and that state stays empty.
    The flows keep one fixed capacity (capacity="fixed", unless overridden): the comparison is
    about the base distribution, and every variant should have the same flexibility."""
    overrides = {"capacity": "fixed", **overrides}
    return {
        "standard K=3": CFlowHMMConfig(num_states=3, base=base, **overrides),
        "standard K=4": CFlowHMMConfig(num_states=4, base=base, **{"init": "kmeans", **overrides}),
        f"mixture base (M={components}) K=3": CFlowHMMConfig(num_states=3, base=base, base_components=components, **overrides),
    }


def marginal_log_density(model, weights=None):
    """x (N, 2) -> log sum_k w_k p(x | k) in data units; w default: the stationary occupancy
    estimated from the model's own left-to-right chain (uniform if not given)."""
    from cflow_jax.model.hmm import emission_log_likes

    k = model.num_states
    w = np.full(k, 1.0 / k) if weights is None else np.asarray(weights, np.float64)
    log_w = jnp.asarray(np.log(np.maximum(w / w.sum(), 1e-30)), model.shift.dtype)
    fn = jax.jit(lambda m, x: jax.scipy.special.logsumexp(emission_log_likes(m, x) + log_w, axis=-1))
    return lambda x: np.asarray(fn(model, jnp.asarray(x, model.shift.dtype)))


def _middle_states(x: np.ndarray, states: np.ndarray, num_states: int) -> list[int]:
    out = []
    for k in range(num_states):
        pts = x[states == k]
        if len(pts) and abs(float(pts[:, 0].mean())) < 1.5:
            out.append(k)
    return out


def sample_metrics(x, states, num_states: int) -> dict:
    """Metrics of sampled keyframes x (N, T, 2) with their states (N, T)."""
    x = np.asarray(x, np.float64).reshape(-1, 2)
    states = np.asarray(states).reshape(-1)
    middle = _middle_states(x, states, num_states)
    mid = np.isin(states, middle)
    dist = np.min(np.linalg.norm(x[:, None, :] - CENTRES[None], axis=-1), axis=1)
    return {
        "gap_fraction": gap_fraction(x),
        "gap_fraction_middle": gap_fraction(x[mid]) if mid.any() else float("nan"),
        "middle_states": middle,
        "mean_dist_to_centre": float(dist.mean()),
        "off_cluster_fraction": float(np.mean(dist > 3 * TOY_STD)),
        "num_keyframes": int(len(x)),
    }


def _per_keyframe(model, demos) -> float:
    import cflow_jax as cj

    return float(np.sum(np.asarray(cj.log_likelihood(model, demos), np.float64)) / float(np.sum(np.asarray(demos.lengths))))


def run_disjoint(
    key=None,
    num_train: int = 100,
    num_test: int = 500,
    num_samples: int = 2000,
    guided_pool: int = 20000,
    guided_keep: float = 0.1,
    components: int = 2,
    base: str = "gaussian_init",
    restarts: int = 3,
    return_models: bool = True,
    **config_overrides,
) -> dict:
    """Fits the unimodal K=3, unimodal K=4 and mixture-base K=3 C-FlowHMMs on the toy data and
    measures gap fractions of their samples and held-out log-likelihoods.

    key: PRNGKey (data, fits, samples; default PRNGKey(0)). num_train / num_test: toy sequences
    (3 keyframes each) to fit on / to score. num_samples: sequences drawn per model.
    Likelihood-guided sampling (the thesis' weak fix): draw ``guided_pool`` sequences from the
    unimodal K=3 model and keep the ``guided_keep`` fraction with the highest log p(x).
    components, base, config_overrides: the models' settings (``variant_configs``).
    restarts: every variant is fitted from this many keys and the fit with the highest final
    training log-likelihood is kept (the EM program compiles once per config, so extra
    restarts cost well under a second each here); it guards K=4 against a bad k-means start.

    Returns {"results": {variant: metrics}, "settings": {...}, "seconds": ..., and with
    return_models: "models", "samples" (variant -> (N, T, 2) array), "train" (Demos)}.
    """
    import cflow_jax as cj

    key = jax.random.PRNGKey(0) if key is None else key
    k_train, k_test, k_fit, k_sample, k_guided = jax.random.split(key, 5)
    train, _, _ = toy_clusters(k_train, num_train)
    test, _, _ = toy_clusters(k_test, num_test)
    length = int(train.x.shape[1])
    configs = variant_configs(components, base, **config_overrides)
    t0 = time.perf_counter()
    results, models, samples = {}, {}, {}
    for name, cfg in configs.items():
        t = time.perf_counter()
        with warnings.catch_warnings():
            # The K=4 variant has more states than the 3 keyframes on purpose (the thesis' row that
            # shows what one more state does); its demonstrations pass different states.
            warnings.simplefilter("ignore", MoreStatesThanKeyframesWarning)
            fits = [cj.fit(cfg, train, key=jax.random.fold_in(k_fit, r)) for r in range(max(1, restarts))]
        final = [float(np.asarray(m.info.trace)[int(m.info.iterations) - 1]) for m in fits]
        model = fits[int(np.nanargmax(final))]
        fit_s = time.perf_counter() - t
        s, st = cj.sample(model, k_sample, num_samples, length)
        ll = _per_keyframe(model, test)
        results[name] = {
            "num_states": cfg.num_states,
            "base": cfg.base,
            "base_components": cfg.base_components,
            "held_out_ll_per_keyframe": ll,
            "train_ll_per_keyframe": max(final) / length,  # the E-step's value at the last iteration
            "restart_train_ll_per_keyframe": [f / length for f in final],
            "em_iterations": int(model.info.iterations),
            "fit_seconds": fit_s,
            **sample_metrics(s.x, st, cfg.num_states),
        }
        models[name], samples[name] = model, np.asarray(s.x)
    # Likelihood-guided sampling with the unimodal K=3 model.
    std3 = models["standard K=3"]
    pool, pool_states = cj.sample(std3, k_guided, guided_pool, length)
    scores = np.asarray(cj.log_likelihood(std3, pool))
    keep = np.argsort(-scores)[: max(1, int(round(guided_keep * guided_pool)))]
    guided_x, guided_states = np.asarray(pool.x)[keep], np.asarray(pool_states)[keep]
    guided_name = f"likelihood-guided (top {guided_keep:.0%}) K=3"
    results[guided_name] = {
        "num_states": 3,
        "base": std3.config.base,
        "base_components": 1,
        "held_out_ll_per_keyframe": results["standard K=3"]["held_out_ll_per_keyframe"],
        "train_ll_per_keyframe": results["standard K=3"]["train_ll_per_keyframe"],
        "em_iterations": results["standard K=3"]["em_iterations"],
        "guided_pool": guided_pool,
        **sample_metrics(guided_x, guided_states, 3),
    }
    samples[guided_name] = guided_x
    order = ["standard K=3", "standard K=4", guided_name, list(configs)[2]]
    out = {
        "results": {n: results[n] for n in order},
        "settings": {
            "num_train": num_train,
            "num_test": num_test,
            "num_samples": num_samples,
            "guided_pool": guided_pool,
            "guided_keep": guided_keep,
            "components": components,
            "restarts": restarts,
            "base": base,
            "config_overrides": config_overrides,
            "gap_region": TOY_GAP_REGION._asdict(),
            "true_mean_dist_to_centre": TRUE_MEAN_DIST,
        },
        "seconds": time.perf_counter() - t0,
    }
    if return_models:
        out.update(models=models, samples={n: samples[n] for n in order}, train=train)
    return out


def summary_rows(result: dict) -> tuple[list[str], list[list]]:
    """(header, rows) of the table of gap fractions and held-out log-likelihoods."""
    header = ["model", "K", "gap fraction (all)", "gap fraction (middle state)", "off-cluster fraction", "held-out log-lik / keyframe", "mean dist. to centre"]
    pct = lambda v: f"{100 * v:.2f} %"
    rows = [
        [n, r["num_states"], pct(r["gap_fraction"]), pct(r["gap_fraction_middle"]), pct(r["off_cluster_fraction"]), r["held_out_ll_per_keyframe"], r["mean_dist_to_centre"]]
        for n, r in result["results"].items()
    ]
    return header, rows


def to_json(result: dict) -> dict:
    """The JSON-serialisable part of a ``run_disjoint`` result."""
    return {k: v for k, v in result.items() if k in ("results", "settings", "seconds")}


def main(argv=None):
    from cflow_jax.experiments.store import markdown_table, write_json

    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", default="results/disjoint.json")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--components", type=int, default=2)
    ap.add_argument("--base", default="gaussian_init", choices=("gaussian_init", "standard"))
    args = ap.parse_args(argv)
    res = run_disjoint(jax.random.PRNGKey(args.seed), components=args.components, base=args.base, return_models=False)
    from pathlib import Path

    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    write_json(args.out, to_json(res))
    print(markdown_table(*summary_rows(res)))
    print(f"{res['seconds']:.1f} s; wrote {args.out}")


if __name__ == "__main__":
    main()
