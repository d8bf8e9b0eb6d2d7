"""Small timing helpers shared by the benchmark scripts (no dependency beyond the standard library).

- ``time_repeats(fn, repeats, warmup)``: wall times of ``fn()``, after ``warmup`` untimed calls.
- ``summary(times)``: median, min, max and count of a list of seconds.
- ``run_worker(argv, env=..., unset=..., timeout=...)``: runs a command in a fresh
  subprocess (a cold start: nothing imported, nothing compiled) and returns the JSON
  object that the command printed as its last stdout line, or ``{"error": ...}``.
- ``emit(obj)``: what a worker calls to hand its JSON back.
- ``machine_info()`` and ``write_json(path, obj)``.

A function that returns JAX arrays must block on them itself (``jax.block_until_ready``).
"""

from __future__ import annotations

import json
import os
import platform
import statistics
import subprocess
import sys
import time
from typing import Callable, Iterable, Mapping


def time_call(fn: Callable[[], object]) -> tuple[float, object]:
    """(seconds, result) of one call."""
    start = time.perf_counter()
    result = fn()
    return time.perf_counter() - start, result


def time_repeats(fn: Callable[[], object], repeats: int = 7, warmup: int = 1) -> list[float]:
    """Seconds of each of ``repeats`` calls of ``fn`` after ``warmup`` untimed calls."""
    for _ in range(warmup):
        fn()
    return [time_call(fn)[0] for _ in range(repeats)]


def summary(times: Iterable[float]) -> dict:
    times = list(times)
    if not times:
        return {"median_s": None, "min_s": None, "max_s": None, "n": 0}
    return {"median_s": statistics.median(times), "min_s": min(times), "max_s": max(times), "n": len(times)}


def run_worker(argv: list[str], env: Mapping[str, str] | None = None, unset: Iterable[str] = (), timeout: float = 600.0) -> dict:
    """Runs ``argv`` in a fresh process; returns its last stdout line parsed as JSON.

    env: variables to set; unset: variables to remove (both for that process only).
    A failure or time-out returns {"error": message} instead of raising.
    """
    child_env = dict(os.environ)
    for name in unset:
        child_env.pop(name, None)
    child_env.update(env or {})
    start = time.perf_counter()
    try:
        proc = subprocess.run(argv, env=child_env, capture_output=True, text=True, timeout=timeout)
    except subprocess.TimeoutExpired:
        return {"error": f"timed out after {timeout:.0f} s", "process_s": time.perf_counter() - start}
    elapsed = time.perf_counter() - start
    lines = [line for line in proc.stdout.splitlines() if line.strip()]
    if proc.returncode != 0 or not lines:
        tail = (proc.stderr or proc.stdout).strip().splitlines()[-5:]
        return {"error": f"exit {proc.returncode}: " + " | ".join(tail), "process_s": elapsed}
    try:
        result = json.loads(lines[-1])
    except json.JSONDecodeError:
        return {"error": "no JSON on the last stdout line: " + lines[-1][:200], "process_s": elapsed}
    result.setdefault("process_s", elapsed)
    return result


def emit(obj: dict) -> None:
    """Prints ``obj`` as one JSON line (the last line a worker writes)."""
    sys.stdout.write("\n" + json.dumps(obj) + "\n")
    sys.stdout.flush()


def machine_info() -> dict:
    info = {"python": platform.python_version(), "machine": platform.machine(), "cpus": os.cpu_count()}
    try:
        info["load_average_1_5_15"] = os.getloadavg()
    except OSError:
        pass
    return info


def write_json(path: str, obj: dict) -> None:
    with open(path, "w") as f:
        json.dump(obj, f, indent=2, sort_keys=False)
        f.write("\n")


# Pinned OpenBLAS settings some machines export; unset together so numpy picks its own kernel.
OPENBLAS_PINS = ("OPENBLAS_CORETYPE", "OPENBLAS_L2_SIZE")

# (label, env, unset) for timing hmmlearn / numpy with one OpenBLAS thread and with the default.
HMMLEARN_THREAD_SETTINGS = (
    ("OPENBLAS_NUM_THREADS=1", {"OPENBLAS_NUM_THREADS": "1"}, OPENBLAS_PINS),
    ("default threads", {}, OPENBLAS_PINS + ("OPENBLAS_NUM_THREADS",)),
)


def spawn_self(script: str, args, timeout: float, env=None, unset=()) -> dict:
    """Runs ``python script --worker ARGS...`` in a fresh process (see run_worker)."""
    return run_worker([sys.executable, os.path.abspath(script), "--worker", *map(str, args)], env=env, unset=unset, timeout=timeout)
