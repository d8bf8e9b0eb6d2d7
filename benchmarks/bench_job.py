"""The job a new user runs first: fit a goal model, then its default cross-fitted monitor.

    .venv/bin/python benchmarks/bench_job.py [--repeats 3] [--shape Angle] [--library DIR ...]

The README's first lines on one LASA shape (2 of 7 demos train, K=5): ``cj.fit`` then
``cj.fit_monitor(model, train.success, train.near_miss, groups=...)`` (cross-fitted by
demonstration, the default features, predicting with the fold models), for the Gaussian
HMM and for the default C-FlowHMM (``capacity="auto"`` with the demo ids). Every row is a
fresh process with the compilation cache off (CFLOW_JAX_CACHE_DIR=off), data loading
excluded; it times the job twice: the first call (cold: compilation included) and the
second (warm: the same call again, so the same work without compilation). The rows alternate
(Gaussian, C-FlowHMM, Gaussian, ...), so both see the same load; the ratios C-FlowHMM /
Gaussian are the figures to read (of the medians, and the median of each run's own ratio, the
Gaussian run just before it: robust to a load that drifts). ``--library DIR`` (repeatable) times the cflow_jax found
under DIR instead of this checkout (e.g. an older commit unpacked with ``git archive``),
each library in the same run.
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import _timing  # noqa: E402

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
KINDS = ("gaussian", "cflow")


def worker(kind: str, shape: str, num_states: int) -> dict:
    import jax

    import cflow_jax as cj

    data = cj.datasets.lasa_keyframes(shape, jax.random.PRNGKey(0))
    train, _ = cj.datasets.train_test_split(data, jax.random.PRNGKey(1))
    flow = kind == "cflow"
    cfg = cj.CFlowHMMConfig(num_states=num_states) if flow else cj.GaussianHMMConfig(num_states=num_states)
    out = {"library": os.path.dirname(os.path.dirname(os.path.abspath(cj.__file__)))}
    for call in ("first", "second"):
        t0 = time.perf_counter()
        model = cj.fit(cfg, train.success, key=0, groups=train.success_ids if flow else None)
        jax.block_until_ready(model.log_initial)
        t1 = time.perf_counter()
        mon = cj.fit_monitor(model, train.success, train.near_miss, groups=(train.success_ids, train.near_miss_ids), key=0)
        jax.block_until_ready(mon.weights)
        t2 = time.perf_counter()
        out.update({f"fit_{call}": t1 - t0, f"monitor_{call}": t2 - t1, f"job_{call}": t2 - t0})
        if flow:
            out[f"chosen_{call}"] = int(model.info.capacity.chosen)
    return out


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--shape", default="Angle")
    p.add_argument("--num-states", type=int, default=5)
    p.add_argument("--library", action="append", default=None, help="a directory holding the cflow_jax package to time (repeatable)")
    p.add_argument("--out", default=None, help="write the runs and medians as JSON here")
    p.add_argument("--worker", nargs=3, help=argparse.SUPPRESS)
    args = p.parse_args()
    if args.worker:
        _timing.emit(worker(args.worker[0], args.worker[1], int(args.worker[2])))
        return
    libraries = args.library or [ROOT]
    runs = {(lib, kind): [] for lib in libraries for kind in KINDS}
    for _ in range(args.repeats):
        for lib in libraries:
            for kind in KINDS:
                env = {"PYTHONPATH": os.path.abspath(lib), "CFLOW_JAX_CACHE_DIR": "off", "JAX_PLATFORMS": os.environ.get("JAX_PLATFORMS", "cpu")}
                out = _timing.spawn_self(__file__, [kind, args.shape, args.num_states], timeout=3600, env=env)
                if "error" in out:
                    raise SystemExit(f"{lib} {kind}: {out['error']}")
                runs[(lib, kind)].append(out)
    med = {key: {k: statistics.median(r[k] for r in rs) for k in rs[0] if k.startswith(("fit_", "monitor_", "job_"))} for key, rs in runs.items()}
    print(f"fit + cross-fitted monitor, LASA {args.shape}, K={args.num_states}, fresh processes, cache off, medians of {args.repeats}")
    print("| library | model | fit cold | monitor cold | job cold | job warm | job / Gaussian's, cold | warm | cold, median of the runs' ratios |")
    print("|---|---|---|---|---|---|---|---|---|")
    for lib in libraries:
        g = med[(lib, "gaussian")]
        for kind in KINDS:
            m = med[(lib, kind)]
            paired = statistics.median(c["job_first"] / a["job_first"] for a, c in zip(runs[(lib, "gaussian")], runs[(lib, kind)]))
            print(f"| {lib} | {kind} | {m['fit_first']:.1f} s | {m['monitor_first']:.1f} s | {m['job_first']:.1f} s | {m['job_second']:.2f} s "
                  f"| {m['job_first'] / g['job_first']:.2f}x | {m['job_second'] / g['job_second']:.1f}x | {paired:.2f}x |")
    info = _timing.machine_info()
    print(info)
    if args.out:
        _timing.write_json(args.out, {"medians": {f"{lib} {kind}": v for (lib, kind), v in med.items()},
                                      "runs": {f"{lib} {kind}": v for (lib, kind), v in runs.items()}, "machine": info})


if __name__ == "__main__":
    main()
