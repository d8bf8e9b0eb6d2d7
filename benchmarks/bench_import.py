"""Start-up costs in fresh processes: ``import cflow_jax`` against ``import jax``, ``cflow-jax --help``,
the command line's error paths (a missing or malformed file, a missing checkpoint: answered
before jax is imported), and the first Gaussian HMM fit with an empty and with a filled
persistent compilation cache.

    .venv/bin/python benchmarks/bench_import.py [--repeats 5] [--fit-repeats 3] [--out results.json]

Each measurement runs in its own subprocess (nothing imported, nothing compiled before it);
import times are measured inside the process (interpreter start-up excluded), ``--help`` as
the whole process's wall time. The fit is the issue's setting: K=9, 200 sequences of T=100,
D=8, 20 EM iterations (the fit call only, data generation and imports excluded).
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

IMPORTS = {
    "import jax": "import jax",
    "import cflow_jax": "import cflow_jax",
    "import cflow_jax + core API (cj.fit, cj.Demos, ...)": "import cflow_jax as cj; cj.fit, cj.Demos, cj.log_likelihood, cj.sweep, cj.fit_monitor",
}

FIT = """
import time, numpy as np
import cflow_jax as cj
rng = np.random.default_rng(0)
x = rng.normal(size=(200, 100, 8)) + np.linspace(0, 4, 100)[None, :, None]
demos = cj.Demos.from_sequences(x)
cfg = cj.GaussianHMMConfig(num_states=9, max_iters=20, tol=0.0)
t = time.perf_counter()
model = cj.fit(cfg, demos, key=0)
model.log_initial.block_until_ready()
print(time.perf_counter() - t)
"""


# Command lines that must fail fast, run in a folder holding a good and a malformed CSV.
CLI_ERRORS = {
    "fit --data missing.csv": ["fit", "--data", "missing.csv", "--out", "m"],
    "fit --data bad_header.csv": ["fit", "--data", "bad_header.csv", "--out", "m"],
    "score --model missing_dir --data good.csv": ["score", "--model", "missing_dir", "--data", "good.csv"],
    "monitor --model missing_dir --train good.csv --test good.csv": ["monitor", "--model", "missing_dir", "--train", "good.csv", "--test", "good.csv"],
}


def _env(**changes) -> dict:
    env = dict(os.environ, PYTHONPATH=str(ROOT), JAX_PLATFORMS=os.environ.get("JAX_PLATFORMS", "cpu"))
    env.update(changes)
    return env


def _last_float(args, env) -> float:
    out = subprocess.run(args, env=env, capture_output=True, text=True, check=True).stdout
    return float(out.strip().splitlines()[-1])


def time_import(statement: str, repeats: int) -> list[float]:
    code = f"import time; t = time.perf_counter(); {statement}; print(time.perf_counter() - t)"
    return [_last_float([sys.executable, "-c", code], _env(CFLOW_JAX_CACHE_DIR="off")) for _ in range(repeats)]


def time_cli(argv, repeats: int, cwd=None, fails: bool = False) -> list[float]:
    """Wall times of whole ``python -m cflow_jax.cli ARGV`` processes (failing ones when ``fails``)."""
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        run = subprocess.run([sys.executable, "-m", "cflow_jax.cli", *argv], env=_env(CFLOW_JAX_CACHE_DIR="off"), cwd=cwd, capture_output=True)
        times.append(time.perf_counter() - t)
        if (run.returncode != 0) != fails:
            raise RuntimeError(f"cflow-jax {' '.join(argv)} exited {run.returncode}: {run.stderr[-500:]}")
    return times


def time_cli_errors(repeats: int) -> dict:
    with tempfile.TemporaryDirectory() as folder:
        Path(folder, "good.csv").write_text("demo_id,keyframe,a,label\n0,0,1,1\n0,1,2,1\n1,0,1,0\n1,1,3,0\n")
        Path(folder, "bad_header.csv").write_text("x,y\n1,2\n")
        return {f"cflow-jax {name} (error)": time_cli(argv, repeats, folder, fails=True) for name, argv in CLI_ERRORS.items()}


def time_fit(repeats: int) -> dict:
    empty, filled, off = [], [], []
    root = Path(tempfile.mkdtemp(prefix="cflow_jax_bench_cache_"))
    try:
        for i in range(repeats):
            off.append(_last_float([sys.executable, "-c", FIT], _env(CFLOW_JAX_CACHE_DIR="off")))
            empty.append(_last_float([sys.executable, "-c", FIT], _env(CFLOW_JAX_CACHE_DIR=str(root / f"empty{i}"))))
        shared = root / "filled"
        _last_float([sys.executable, "-c", FIT], _env(CFLOW_JAX_CACHE_DIR=str(shared)))
        for _ in range(repeats):
            filled.append(_last_float([sys.executable, "-c", FIT], _env(CFLOW_JAX_CACHE_DIR=str(shared))))
        size = sum(p.stat().st_size for p in shared.rglob("*") if p.is_file())
        count = sum(1 for p in shared.rglob("*") if p.is_file())
    finally:
        shutil.rmtree(root, ignore_errors=True)
    return {"cache off": off, "empty cache": empty, "filled cache": filled, "cache_files": count, "cache_bytes": size}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--fit-repeats", type=int, default=3)
    parser.add_argument("--no-fit", action="store_true")
    parser.add_argument("--out")
    args = parser.parse_args(argv)

    results = {name: time_import(stmt, args.repeats) for name, stmt in IMPORTS.items()}
    results["cflow-jax --help (whole process)"] = time_cli(["--help"], args.repeats)
    results.update(time_cli_errors(args.repeats))
    fit = None if args.no_fit else time_fit(args.fit_repeats)
    rows = dict(results)
    if fit is not None:
        rows.update({f"Gaussian fit call (K=9, R=200, T=100, D=8, 20 it), {k}": v for k, v in fit.items() if isinstance(v, list)})
    width = max(map(len, rows)) + 2
    print(f"{'fresh process':<{width}} {'median s':>9} {'min s':>7} {'max s':>7}")
    for name, times in rows.items():
        print(f"{name:<{width}} {statistics.median(times):>9.3f} {min(times):>7.3f} {max(times):>7.3f}")
    base = statistics.median(results["import jax"])
    for name in list(IMPORTS)[1:]:
        print(f"{name}: import jax {statistics.median(results[name]) - base:+.3f} s")
    if fit is not None:
        print(f"filled cache: {fit['cache_files']} files, {fit['cache_bytes'] / 1e6:.1f} MB for this fit")
    if args.out:
        Path(args.out).write_text(json.dumps({"imports": results, "fit": fit, "load": os.getloadavg()}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
