import os
import shutil
import tempfile

os.environ.setdefault("JAX_PLATFORMS", "cpu")
# cflow_jax turns on jax's persistent compilation cache (default ~/.cache/cflow_jax/xla). The
# suite gives it a fresh, empty directory of its own unless CFLOW_JAX_CACHE_DIR is set: the
# controller makes it, the xdist workers and every subprocess they start (command line,
# notebooks) inherit it, and it is removed at the end. So a run starts cold, as on a clean
# machine, nothing is written to the user's cache, and a program compiled by one process is
# not compiled again by another. The cache's own tests (test_compile_cache.py) run it in
# subprocesses with their own directories.
_SUITE_CACHE = None
if "CFLOW_JAX_CACHE_DIR" not in os.environ:
    _SUITE_CACHE = os.environ["CFLOW_JAX_CACHE_DIR"] = tempfile.mkdtemp(prefix="cflow_jax_suite_xla_")
# The tests in this process are bound by compilation (hundreds of small programs, most run a
# few times): XLA's CPU backend compiles them without LLVM's optimisation passes (measured:
# about a fifth less CPU time). Results can differ from XLA's defaults in the last bits (LLVM
# may contract and reorder floating-point operations), so a test compares what it computes in
# one setting; every test also passes with XLA's defaults (CFLOW_JAX_TEST_XLA_DEFAULTS=1 make
# test). The end-to-end runs in subprocesses (the README's examples, the notebooks, which are
# compared with outputs committed from a user's run) run as a user runs them, with the user's
# XLA_FLAGS (``users_env``): they run long flow fits, which unoptimised code makes up to twice
# as slow.
_USER_FLAGS_VAR = "_CFLOW_JAX_TEST_USER_XLA_FLAGS"
if _USER_FLAGS_VAR not in os.environ:  # the controller; its xdist workers inherit it
    os.environ[_USER_FLAGS_VAR] = os.environ.get("XLA_FLAGS", "")
    if os.environ.get("CFLOW_JAX_TEST_XLA_DEFAULTS", "") not in ("1", "true", "yes"):
        test_flags = {
            "xla_backend_optimization_level": "0",
            # Each program's machine code in one piece, not split into parts compiled on threads:
            # the two xdist workers already keep both cores busy, and the splitting costs CPU time.
            "xla_cpu_parallel_codegen_split_count": "1",
            # XLA's legacy CPU emitters for every program, as cj.fit's own programs use them
            # (cflow_jax/_utils/fit_compile.py): they compile the tests' small programs in about
            # 40 % less time (paired, docs/testing.md "Where the time goes").
            "xla_cpu_use_fusion_emitters": "false",
        }
        flags = os.environ.get("XLA_FLAGS", "")  # a flag the user set keeps the user's value
        flags += "".join(f" --{name}={value}" for name, value in test_flags.items() if name not in flags)
        os.environ["XLA_FLAGS"] = flags.strip()

import jax
import numpy as np
import pytest


def users_env(**extra) -> dict:
    """This process' environment with the user's XLA_FLAGS (and ``extra``), for a subprocess that
    runs as a user runs it."""
    env = {**os.environ, **extra}
    env["XLA_FLAGS"] = os.environ[_USER_FLAGS_VAR]
    return env


def pytest_collection_modifyitems(config, items):
    """The long end-to-end tests (marked slow or notebook) first: the xdist workers take them
    before the short ones, so that both finish together instead of one waiting for a late long test."""
    items.sort(key=lambda item: 0 if item.get_closest_marker("slow") or item.get_closest_marker("notebook") else 1)


def pytest_unconfigure(config):
    if _SUITE_CACHE is not None and not hasattr(config, "workerinput"):  # the controller (or a run without xdist)
        shutil.rmtree(_SUITE_CACHE, ignore_errors=True)


@pytest.fixture
def x64():
    """Runs a test in float64."""
    with jax.enable_x64(True):
        yield


@pytest.fixture
def rng():
    return np.random.default_rng(0)


def random_hmm_arrays(rng, num_states, num_steps):
    """Random log initial (K,), log transition (K, K) and log-likelihoods (T, K) in float64."""
    init = rng.dirichlet(np.ones(num_states))
    trans = rng.dirichlet(np.ones(num_states), size=num_states)
    log_likes = rng.normal(scale=2.0, size=(num_steps, num_states))
    return np.log(init), np.log(trans), log_likes


# One small flow config for most fits: every distinct config (and data shape) compiles its own EM program.
# capacity="fixed": the tests of fitting mechanics fit one model, not a capacity search.
SMALL_FLOW = dict(num_layers=2, hidden_width=16, hidden_layers=1, m_step_steps=10, max_iters=40, capacity="fixed")


def shapes_hmm(rng, num_sequences, noise=0.15):
    """3 left-to-right states, 2-3 keyframes each: a banana, a ring, a flipped banana (2-D)."""
    seqs = []
    for _ in range(num_sequences):
        points = []
        for k, duration in enumerate(rng.integers(2, 4, size=3)):
            for _ in range(duration):
                u = rng.normal()
                if k == 0:
                    points.append([u - 4.0, 0.6 * u * u - 1.0 + noise * rng.normal()])
                elif k == 1:
                    a, r = rng.uniform(0, 2 * np.pi), 1.5 + noise * rng.normal()
                    points.append([r * np.cos(a), r * np.sin(a)])
                else:
                    points.append([u + 4.0, -0.6 * u * u + 1.0 + noise * rng.normal()])
        seqs.append(np.array(points))
    return seqs


def badly_scaled_sequences(rng, num_sequences=8):
    """(6, 3) sequences with values near 1e4, a constant column, and the last two keyframes of
    every demo at one point (as every LASA demo ends at the origin)."""
    seqs = []
    for _ in range(num_sequences):
        x = rng.normal(size=(6, 3))
        x[:, 0] = x[:, 0] * 1e4 + 1e4
        x[:, 2] = 5.0
        x[-2:, :2] = [2e4, 0.0]
        seqs.append(x)
    return seqs


def grid_density(log_prob_fn, half_width: float, num: int):
    """Densities of every state on a square 2-D grid. -> grid (G, 2), density (G, K), cell area."""
    import jax
    import jax.numpy as jnp

    g = np.linspace(-half_width, half_width, num)
    grid = np.stack(np.meshgrid(g, g, indexing="ij"), -1).reshape(-1, 2)
    dens = np.exp(np.asarray(jax.jit(log_prob_fn)(jnp.asarray(grid))))
    return grid, dens, (g[1] - g[0]) ** 2


@pytest.fixture(autouse=True)
def _release_compiled_programs():
    """A worker runs hundreds of tests and compiles thousands of programs: keep it under the
    kernel's memory-map limit, where XLA's CPU compiler would segfault (cflow_jax._utils.memory_maps)."""
    yield
    from cflow_jax._utils.memory_maps import release_if_crowded

    release_if_crowded(fraction=0.3)
