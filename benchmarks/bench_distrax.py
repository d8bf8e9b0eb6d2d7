"""distrax against the hand-written formulas on the hot path: the C-FlowHMM's base log-density
inside the gradient M-step (20 AdamW steps on N keyframes x K states), for the standard-normal
base and the mixture base (distrax.MixtureSameFamily), plus their log-probabilities alone.

    .venv/bin/python benchmarks/bench_distrax.py [--repeats 20] [--n 400] [--out results.json]

Both variants run in the same process, interleaved (ABAB...), jitted, after a first call;
the figure is the median over repeats. The library keeps the hand-written log-densities
(distrax measured slower) and uses distrax for the distributions themselves and sampling.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
os.environ.setdefault("JAX_PLATFORMS", "cpu")

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402

from cflow_jax.emissions import base_distributions, flow  # noqa: E402

def distrax_standard_normal_log_prob(z):
    return base_distributions.standard_normal(z.shape[-1], z.dtype).log_prob(z)


def distrax_mixture_log_prob(config, mixture, z, c):
    return base_distributions.mixture_distribution(config, mixture, c).log_prob(z)


VARIANTS = {
    "distrax": (distrax_standard_normal_log_prob, distrax_mixture_log_prob),
    "hand-written": (base_distributions.standard_normal_log_prob, base_distributions.mixture_log_prob),  # the library's
}


def programs(components: int, n: int, k: int, d: int):
    """{variant: (m_step, log_prob)} jitted closures over the same data and parameters."""
    cfg = flow.CFlowHMMConfig(num_states=k, base_components=components, capacity="fixed")
    key = jax.random.PRNGKey(0)
    x = jax.random.normal(key, (n, d))
    w = jax.nn.softmax(jax.random.normal(jax.random.PRNGKey(1), (n, k)), axis=-1)
    params = flow.init_params(cfg, key, x, w)
    opt = flow.init_optimizer(cfg, params)
    out = {}
    for name, (std, mix) in VARIANTS.items():
        flow.standard_normal_log_prob, flow.mixture_log_prob = std, mix  # what flow.base_log_prob calls
        m_step = jax.jit(lambda p, o: flow.m_step(cfg, p, o, x, w, jax.random.PRNGKey(2)))
        log_prob = jax.jit(jax.value_and_grad(lambda p: jnp.sum(flow.log_prob(cfg, p, x))))
        jax.block_until_ready(m_step(params, opt))  # compiled with this variant's functions
        jax.block_until_ready(log_prob(params))
        out[name] = (lambda f=m_step: f(params, opt), lambda f=log_prob: f(params))
    flow.standard_normal_log_prob, flow.mixture_log_prob = VARIANTS["hand-written"]
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=20)
    ap.add_argument("--n", type=int, default=400, help="keyframes in the M-step")
    ap.add_argument("--out")
    args = ap.parse_args(argv)
    results = {"problem": {"N": args.n, "K": 9, "D": 4, "m_step_steps": 20}, "device": str(jax.devices()[0])}
    for components, base in ((1, "standard normal"), (3, "mixture (M=3)")):
        progs = programs(components, args.n, 9, 4)
        times = {(v, part): [] for v in progs for part in ("m_step", "log_prob_and_grad")}
        for _ in range(args.repeats):
            for v, (m_step, log_prob) in progs.items():
                for part, fn in (("m_step", m_step), ("log_prob_and_grad", log_prob)):
                    t = time.perf_counter()
                    jax.block_until_ready(fn())
                    times[v, part].append(time.perf_counter() - t)
        results[base] = {f"{v} {part}": statistics.median(ts) * 1e3 for (v, part), ts in times.items()}
    for base in ("standard normal", "mixture (M=3)"):
        print(f"{base}:")
        for name, ms in results[base].items():
            print(f"  {name:32s} {ms:8.3f} ms")
    if args.out:
        with open(args.out, "w") as f:
            json.dump(results, f, indent=1)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
