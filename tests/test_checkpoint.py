"""Checkpoints: round trips for every model kind and for sweeps, atomic saves, clear errors, resumable fits."""

import dataclasses
import json
import os
import shutil

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import cflow_jax as cj
from cflow_jax import emissions
from cflow_jax.storage import io as checkpoint_io

SMALL = {"num_layers": 2, "hidden_width": 8, "hidden_layers": 1, "m_step_steps": 2, "num_components": 2}


def small_config(cls, **changes):
    """A small config of a registered kind: num_states and max_iters, and small flows where it has such fields."""
    names = {f.name for f in dataclasses.fields(cls)}
    return cls(num_states=3, max_iters=3, **{k: v for k, v in SMALL.items() if k in names}, **changes)


def ramp_sequences(rng, count=10, dim=3):
    return [rng.normal(size=(n, dim)) + np.linspace(0, 4, n)[:, None] for n in rng.integers(4, 9, size=count)]


def assert_same_tree(a, b):
    la, ta = jax.tree_util.tree_flatten(a)
    lb, tb = jax.tree_util.tree_flatten(b)
    assert ta == tb
    for x, y in zip(la, lb):
        x, y = np.asarray(x), np.asarray(y)
        assert x.dtype == y.dtype and x.shape == y.shape
        np.testing.assert_array_equal(x, y)


@pytest.fixture(scope="module")
def seqs():
    return ramp_sequences(np.random.default_rng(0))


@pytest.fixture(scope="module")
def gaussian_model(seqs):
    return cj.fit(cj.GaussianHMMConfig(num_states=3, max_iters=10), seqs, key=jax.random.PRNGKey(0))


@pytest.mark.parametrize("config_cls", list(emissions._REGISTRY), ids=lambda c: c.__name__)
def test_round_trip_for_every_registered_kind(config_cls, seqs, tmp_path):
    """A model of every registered kind, and a fit's EM state (optimizer state included), round-trip."""
    from cflow_jax.em import _standardized, em_init, fit_standardizer, initial_model

    cfg = small_config(config_cls)
    demos = cj.Demos.from_sequences(seqs)
    shift, scale = fit_standardizer(demos)
    z = _standardized(demos.x, shift, scale, demos.mask)
    model = initial_model(cfg, jax.random.PRNGKey(1), z, demos.lengths, shift, scale)
    model = model.replace(info=cj.FitInfo(jnp.array(3, jnp.int32), jnp.arange(cfg.max_iters, dtype=z.dtype), jnp.array(True)))
    cj.save(model, tmp_path / "m")
    loaded = cj.load(tmp_path / "m")
    assert type(loaded) is cj.HMM and loaded.config == model.config
    assert type(loaded.emission) is type(model.emission)
    assert_same_tree(loaded, model)
    np.testing.assert_array_equal(np.asarray(cj.log_likelihood(loaded, seqs)), np.asarray(cj.log_likelihood(model, seqs)))
    # A model without FitInfo (e.g. built from parameters) round-trips too.
    cj.save(model.replace(info=None), tmp_path / "bare")
    assert cj.load(tmp_path / "bare").info is None
    state = em_init(model, z, jax.random.PRNGKey(2))
    checkpoint_io.save_fit_state(state, tmp_path / "state", "fingerprint")
    assert_same_tree(checkpoint_io.load_fit_state(tmp_path / "state", cfg, "fingerprint"), state)


def test_fitted_model_round_trip(gaussian_model, seqs, tmp_path):
    cj.save(gaussian_model, tmp_path / "m")
    loaded = cj.load(tmp_path / "m")
    assert_same_tree(loaded, gaussian_model)
    np.testing.assert_array_equal(np.asarray(cj.log_likelihood(loaded, seqs)), np.asarray(cj.log_likelihood(gaussian_model, seqs)))


def test_gaussian_hmm_from_parameters_and_float64_round_trip(x64, tmp_path):
    model = cj.gaussian_hmm([0.5, 0.5], [[0.9, 0.1], [0.2, 0.8]], [[0.0, 0.0], [3.0, 1.0]], [np.eye(2), 2 * np.eye(2)])
    cj.save(model, tmp_path / "g")
    loaded = cj.load(tmp_path / "g")
    assert loaded.log_transition.dtype == jnp.float64
    assert_same_tree(loaded, model)


def test_float64_checkpoint_loaded_under_float32_warns(tmp_path):
    import warnings

    with jax.enable_x64(True):
        cj.save(two_state_model(), tmp_path / "g64")
        with warnings.catch_warnings():
            warnings.simplefilter("error")
            assert cj.load(tmp_path / "g64").shift.dtype == jnp.float64
    with pytest.warns(UserWarning, match="saved in float64 but jax_enable_x64 is off") as record:
        loaded = cj.load(tmp_path / "g64")
    assert loaded.shift.dtype == jnp.float32
    assert record[0].filename == __file__  # points at the caller's cj.load
    cj.save(two_state_model(), tmp_path / "g32")
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        cj.load(tmp_path / "g32")


def test_sweep_round_trip(seqs, tmp_path):
    cfg = cj.GaussianHMMConfig(num_states=3, max_iters=10, init="kmeans")
    res = cj.sweep(cfg, seqs, num_states=[2, 3], seeds=[0, 4], held_out=seqs[:3])
    cj.save(res, tmp_path / "s")
    loaded = cj.load(tmp_path / "s")
    assert isinstance(loaded, cj.SweepResult)
    assert loaded.num_states == (2, 3) and loaded.seeds == (0, 4)
    assert_same_tree(loaded, res)
    for k in (2, 3):
        a, b = loaded.model(num_states=k, seed=4), res.model(num_states=k, seed=4)
        np.testing.assert_array_equal(np.asarray(cj.log_likelihood(a, seqs)), np.asarray(cj.log_likelihood(b, seqs)))
    cj.save(res.replace(held_out_log_likelihood=None), tmp_path / "s2")
    assert cj.load(tmp_path / "s2").held_out_log_likelihood is None


def two_state_model():
    return cj.gaussian_hmm([0.5, 0.5], [[0.9, 0.1], [0.2, 0.8]], [[0.0, 0.0, 0.0], [3.0, 1.0, 0.0]], [np.eye(3), 2 * np.eye(3)])


def test_overwrite_rules(gaussian_model, tmp_path):
    path = tmp_path / "m"
    cj.save(gaussian_model, path)
    other = two_state_model()
    with pytest.raises(FileExistsError, match="overwrite=True"):
        cj.save(other, path)
    assert cj.load(path).num_states == 3
    cj.save(other, path, overwrite=True)
    assert cj.load(path).num_states == 2
    assert sorted(os.listdir(tmp_path)) == ["m"]  # no temporary or old directories left
    foreign = tmp_path / "foreign"
    foreign.mkdir()
    (foreign / "notes.txt").write_text("mine")
    with pytest.raises(ValueError, match="not a cflow_jax checkpoint"):
        cj.save(other, foreign, overwrite=True)
    assert (foreign / "notes.txt").read_text() == "mine"


def test_save_is_atomic_under_a_crash(gaussian_model, tmp_path, monkeypatch):
    path = tmp_path / "m"
    cj.save(gaussian_model, path)
    original = checkpoint_io._write_arrays

    def crash(directory, arrays):
        first = dict(list(arrays.items())[:2])
        original(directory, first)  # a partial write...
        raise RuntimeError("disk full")  # ...then the crash

    monkeypatch.setattr(checkpoint_io, "_write_arrays", crash)
    other = two_state_model()
    with pytest.raises(RuntimeError, match="disk full"):
        cj.save(other, path, overwrite=True)
    with pytest.raises(RuntimeError, match="disk full"):
        cj.save(other, tmp_path / "new")
    monkeypatch.undo()
    assert sorted(os.listdir(tmp_path)) == ["m"]
    assert_same_tree(cj.load(path), gaussian_model)


def _dead_pid() -> int:
    import subprocess
    import sys

    proc = subprocess.Popen([sys.executable, "-c", "pass"])
    proc.wait()
    return proc.pid


def test_save_removes_temporaries_of_killed_saves_but_not_live_ones(tmp_path):
    path = tmp_path / "m"
    cj.save(two_state_model(), path)
    stale = [tmp_path / f".m.tmp-{_dead_pid()}-0123456789ab", tmp_path / ".m.tmp-0123456789ab"]  # old name format too
    live = tmp_path / f".m.tmp-{os.getpid()}-fedcba987654"  # a save in progress in this process
    other = tmp_path / f".other.tmp-{_dead_pid()}-0123456789ab"  # another checkpoint's
    for d in (*stale, live, other):
        (d / "arrays").mkdir(parents=True)
        (d / "arrays" / "partial").write_text("x")
    cj.save(two_state_model(), path, overwrite=True)
    assert not any(d.exists() for d in stale)
    assert live.exists() and other.exists()
    assert_same_tree(cj.load(path), two_state_model())


def test_save_after_a_sigkill_mid_save_cleans_up(tmp_path):
    """A save killed (SIGKILL) while writing keeps the previous checkpoint; the next save removes its leftovers."""
    import signal
    import subprocess
    import sys
    import textwrap
    import time

    path = tmp_path / "m"
    cj.save(two_state_model(), path)
    script = textwrap.dedent(
        f"""
        import time, numpy as np, cflow_jax as cj
        from cflow_jax.storage import io as checkpoint_io
        original = checkpoint_io._write_arrays
        def slow(directory, arrays):
            original(directory, arrays)
            time.sleep(120)
        checkpoint_io._write_arrays = slow
        model = cj.gaussian_hmm([1.0], [[1.0]], [[0.0, 0.0, 0.0]], [np.eye(3)])
        cj.save(model, {str(path)!r}, overwrite=True)
        """
    )
    proc = subprocess.Popen([sys.executable, "-c", script])
    try:
        deadline = time.monotonic() + 120
        while not list(tmp_path.glob(".m.tmp-*/arrays")) and time.monotonic() < deadline and proc.poll() is None:
            time.sleep(0.2)
        assert list(tmp_path.glob(".m.tmp-*/arrays")), "the save never started"
        time.sleep(0.5)
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait()
    assert cj.load(path).num_states == 2  # the previous checkpoint is intact
    assert len(list(tmp_path.glob(".m.tmp-*"))) == 1
    cj.save(two_state_model(), path, overwrite=True)
    assert sorted(os.listdir(tmp_path)) == ["m"]


def test_clear_errors_for_missing_foreign_and_corrupt_directories(gaussian_model, tmp_path):
    with pytest.raises(FileNotFoundError, match="no checkpoint"):
        cj.load(tmp_path / "missing")
    (tmp_path / "file").write_text("x")
    with pytest.raises(ValueError, match="not a cflow_jax checkpoint"):
        cj.load(tmp_path / "file")
    (tmp_path / "foreign").mkdir()
    (tmp_path / "foreign" / "weights.bin").write_bytes(b"\0" * 10)
    with pytest.raises(ValueError, match="not a cflow_jax checkpoint"):
        cj.load(tmp_path / "foreign")

    def fresh(name):
        path = tmp_path / name
        cj.save(gaussian_model, path)
        return path

    path = fresh("bad_json")
    (path / checkpoint_io.META_FILE).write_text("{not json")
    with pytest.raises(ValueError, match="corrupt"):
        cj.load(path)
    path = fresh("other_format")
    (path / checkpoint_io.META_FILE).write_text(json.dumps({"format": "something-else"}))
    with pytest.raises(ValueError, match="not a cflow_jax checkpoint"):
        cj.load(path)
    path = fresh("future")
    meta = json.loads((path / checkpoint_io.META_FILE).read_text())
    (path / checkpoint_io.META_FILE).write_text(json.dumps({**meta, "version": checkpoint_io.VERSION + 1}))
    with pytest.raises(ValueError, match="upgrade"):
        cj.load(path)
    path = fresh("unknown_kind")
    meta["config"]["class"] = "NoSuchHMMConfig"
    (path / checkpoint_io.META_FILE).write_text(json.dumps(meta))
    with pytest.raises(ValueError, match="not a registered emission family"):
        cj.load(path)
    path = fresh("no_arrays")
    shutil.rmtree(path / checkpoint_io.ARRAYS_DIR)
    with pytest.raises(ValueError, match="truncated"):
        cj.load(path)
    path = fresh("truncated_arrays")
    for root, _, files in os.walk(path / checkpoint_io.ARRAYS_DIR):
        for name in files:
            with open(os.path.join(root, name), "r+b") as f:
                f.truncate(max(0, os.path.getsize(os.path.join(root, name)) // 3))
    with pytest.raises(ValueError, match="truncated or corrupt"):
        cj.load(path)
    with pytest.raises(ValueError, match="a model \\(HMM\\) or a SweepResult"):
        cj.save({"a": np.zeros(3)}, tmp_path / "dict")


def test_a_truncated_checkpoint_fails_with_one_clear_error_and_no_stray_tracebacks(seqs, tmp_path, monkeypatch):
    """orbax closed its event loop on the first failed read while tensorstore still completed the
    others, whose callbacks then raised "Event loop is closed" (unraisable exceptions, printed
    as tracebacks after our error: tens for ten loads)."""
    import sys

    from cflow_jax.em import _standardized, fit_standardizer, initial_model

    demos = cj.Demos.from_sequences(seqs)
    shift, scale = fit_standardizer(demos)
    z = _standardized(demos.x, shift, scale, demos.mask)
    model = initial_model(cj.CFlowHMMConfig(num_states=5), jax.random.PRNGKey(0), z, demos.lengths, shift, scale)
    cj.save(model, tmp_path / "sound")
    shutil.copytree(tmp_path / "sound", tmp_path / "cut")
    data = [os.path.join(root, n) for root, _, names in os.walk(tmp_path / "cut" / checkpoint_io.ARRAYS_DIR) for n in names
            if os.path.basename(root) == "d" and "process" in root]
    assert data
    for name in data:  # the arrays' data files lose their last tenth
        with open(name, "r+b") as f:
            f.truncate(int(os.path.getsize(name) * 0.9))
    stray = []
    monkeypatch.setattr(sys, "unraisablehook", lambda u: stray.append(repr(u.exc_value)))
    for _ in range(10):
        with pytest.raises(ValueError, match="truncated or corrupt"):
            cj.load(tmp_path / "cut")
    assert_same_tree(cj.load(tmp_path / "sound"), model)  # and loading goes on working
    assert stray == []


def interrupt_after_saves(monkeypatch, count: int) -> None:
    """Makes the ``count``-th save of a checkpointed fit raise KeyboardInterrupt (after it is written)."""
    saves = []
    original = checkpoint_io.save_fit_state

    def interrupted(*args, **kwargs):
        original(*args, **kwargs)
        saves.append(1)
        if len(saves) == count:
            raise KeyboardInterrupt

    monkeypatch.setattr(checkpoint_io, "save_fit_state", interrupted)


def test_resumed_fit_reaches_the_same_parameters(seqs, tmp_path, monkeypatch):
    cfg = cj.GaussianHMMConfig(num_states=4, max_iters=30, tol=0.0, init="kmeans")
    key = jax.random.key(3)  # a typed key: the checkpoint stores its implementation
    chunked = cj.fit(cfg, seqs, key=key, checkpoint_path=tmp_path / "a", checkpoint_every=7)
    # A fit without checkpoints is one program from data to model: the same fit up to rounding.
    chex.assert_trees_all_close(cj.fit(cfg, seqs, key=key), chunked, rtol=1e-5, atol=1e-6)
    straight = cj.fit(cfg, seqs, key=key, checkpoint_path=tmp_path / "one", checkpoint_every=30)
    assert_same_tree(chunked, straight)  # chunking does not change the result
    state = cj.load(tmp_path / "a")
    assert int(state.iteration) == 30 and int(chunked.info.iterations) == 30

    interrupt_after_saves(monkeypatch, 2)
    with pytest.raises(KeyboardInterrupt):
        cj.fit(cfg, seqs, key=key, checkpoint_path=tmp_path / "b", checkpoint_every=7)
    monkeypatch.undo()
    assert int(cj.load(tmp_path / "b").iteration) == 14
    resumed = cj.fit(cfg, seqs, key=jax.random.key(99), checkpoint_path=tmp_path / "b", checkpoint_every=7, resume=True)
    assert_same_tree(resumed, straight)
    # A finished checkpoint returns its model; resume without a checkpoint starts afresh.
    assert_same_tree(cj.fit(cfg, seqs, key=key, checkpoint_path=tmp_path / "b", resume=True), straight)
    assert_same_tree(cj.fit(cfg, seqs, key=key, checkpoint_path=tmp_path / "c", resume=True), straight)

    with pytest.raises(ValueError, match="other data"):
        cj.fit(cfg, seqs[:5], key=key, checkpoint_path=tmp_path / "b", resume=True)
    with pytest.raises(ValueError, match="same config"):
        cj.fit(cfg.replace(tol=1e-3), seqs, key=key, checkpoint_path=tmp_path / "b", resume=True)
    with pytest.raises(ValueError, match="need a checkpoint_path"):
        cj.fit(cfg, seqs, checkpoint_every=5)
    with pytest.raises(ValueError, match="checkpoint_every"):
        cj.fit(cfg, seqs, checkpoint_path=tmp_path / "d", checkpoint_every=0)
