"""Hidden-state sweeps: masked members equal standalone fits, per-member convergence, sharding."""

import json
import os
import subprocess
import sys
import textwrap

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import cflow_jax as cj
from cflow_jax import emissions
from cflow_jax.em import em_continue
from cflow_jax.results.sweep_result import pad_states, select_states


def ramp_sequences(rng, count=12, dim=3):
    """Noisy ramps of 4..8 keyframes: a left-to-right structure that EM can find."""
    return [rng.normal(size=(n, dim)) + np.linspace(0, 4, n)[:, None] for n in rng.integers(4, 9, size=count)]


def assert_trees_close(a, b, **tol):
    la, ta = jax.tree_util.tree_flatten(a)
    lb, tb = jax.tree_util.tree_flatten(b)
    assert ta == tb
    for x, y in zip(la, lb):
        np.testing.assert_allclose(np.asarray(x), np.asarray(y), **tol)


@pytest.fixture(scope="module")
def sweep64():
    """A float64 k-means sweep whose members converge after different iteration counts."""
    rng = np.random.default_rng(0)
    seqs = ramp_sequences(rng)
    held = ramp_sequences(rng, count=4)
    cfg = cj.GaussianHMMConfig(num_states=3, max_iters=60, tol=1e-4, init="kmeans")
    with jax.enable_x64(True):
        res = cj.sweep(cfg, seqs, num_states=[2, 5], seeds=[0, 7], held_out=held)
    return cfg, seqs, held, res


def test_masked_member_equals_standalone_fit(sweep64):
    cfg, seqs, held, res = sweep64
    assert res.train_log_likelihood.shape == (2, 2) and res.iterations.shape == (2, 2)
    assert res.models.log_transition.shape == (2, 2, 5, 5) and res.config.num_states == 5
    with jax.enable_x64(True):
        for i, k in enumerate(res.num_states):
            for j, seed in enumerate(res.seeds):
                alone = cj.fit(cfg.replace(num_states=k), seqs, key=jax.random.PRNGKey(seed))
                member = res.model(num_states=k, seed=seed)
                assert member.config == alone.config and member.num_states == k
                assert member.emission.means.shape == (k, 3) and bool(jnp.all(member.state_mask))
                assert int(member.info.iterations) == int(alone.info.iterations)
                assert bool(member.info.converged) == bool(alone.info.converged)
                assert_trees_close(member, alone, rtol=1e-8, atol=1e-8)
                ll = np.asarray(cj.log_likelihood(member, seqs))
                np.testing.assert_allclose(ll, np.asarray(cj.log_likelihood(alone, seqs)), rtol=1e-10, atol=1e-8)
                np.testing.assert_allclose(float(res.train_log_likelihood[i, j]), ll.mean(), rtol=1e-10)
                held_ll = np.asarray(cj.log_likelihood(alone, held)).mean()
                np.testing.assert_allclose(float(res.held_out_log_likelihood[i, j]), held_ll, rtol=1e-10)


def test_converged_members_stop_while_others_go_on(sweep64):
    cfg, seqs, _, res = sweep64
    iterations = np.asarray(res.iterations)
    assert len(set(iterations.ravel().tolist())) > 1, iterations
    assert iterations.min() < cfg.max_iters
    trace = np.asarray(res.models.info.trace)  # (2, 2, max_iters)
    for i in range(2):
        for j in range(2):
            n = iterations[i, j]
            assert np.all(np.isfinite(trace[i, j, :n])) and np.all(np.isnan(trace[i, j, n:]))


def test_vmapped_while_loop_freezes_finished_members(x64, rng):
    """One extra EM call under vmap leaves the finished members bit-for-bit unchanged."""
    seqs = ramp_sequences(rng)
    cfg = cj.GaussianHMMConfig(num_states=3, max_iters=40, tol=1e-3, init="kmeans")
    res = cj.sweep(cfg, seqs, num_states=[2, 3], seeds=[0, 1])
    from cflow_jax.em import EMState, _standardized

    demos = cj.Demos.from_sequences(seqs)
    first = jax.tree_util.tree_map(lambda leaf: leaf[0, 0], res.models)
    z = _standardized(demos.x, first.shift, first.scale, demos.mask)
    flat = jax.tree_util.tree_map(lambda leaf: leaf.reshape((-1,) + leaf.shape[2:]), res.models)
    info = flat.info
    states = EMState(info.iterations, flat.replace(info=None), (), info.trace, info.converged.astype(jnp.int32),
                     jnp.stack([jax.random.PRNGKey(0)] * 4))
    again = jax.jit(jax.vmap(lambda s: em_continue(s, z, demos.lengths)))(states)
    np.testing.assert_array_equal(np.asarray(again.iteration), np.asarray(info.iterations))
    for leaf, before in zip(jax.tree_util.tree_leaves(again.model), jax.tree_util.tree_leaves(states.model)):
        np.testing.assert_array_equal(np.asarray(leaf), np.asarray(before))


def test_sweep_is_reproducible_and_seeds_matter(rng):
    seqs = ramp_sequences(rng)
    cfg = cj.GaussianHMMConfig(num_states=3, max_iters=15, init="kmeans")
    a = cj.sweep(cfg, seqs, num_states=[3, 4], seeds=[0, 1])
    b = cj.sweep(cfg, seqs, num_states=[3, 4], seeds=[0, 1])
    for x, y in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    means = np.asarray(a.models.emission.means)
    assert not np.allclose(means[1, 0], means[1, 1]), "different seeds should start k-means differently"
    # Progress mode runs EM in chunks; the result does not change.
    c = cj.sweep(cfg, seqs, num_states=[3, 4], seeds=[0, 1], progress=True)
    np.testing.assert_allclose(np.asarray(c.train_log_likelihood), np.asarray(a.train_log_likelihood), rtol=1e-6)
    np.testing.assert_array_equal(np.asarray(c.iterations), np.asarray(a.iterations))


def test_best_and_bad_arguments(rng):
    seqs = ramp_sequences(rng, count=6)
    cfg = cj.GaussianHMMConfig(num_states=3, max_iters=5)
    res = cj.sweep(cfg, seqs, num_states=[2, 3], seeds=[0])
    k, seed = res.best(by="train")
    assert k in (2, 3) and seed == 0
    with pytest.raises(ValueError, match="held-out"):
        res.best()
    with pytest.raises(ValueError, match="not in this sweep"):
        res.model(num_states=4, seed=0)
    with pytest.raises(ValueError, match="not in this sweep"):
        res.model(num_states=2, seed=3)
    with pytest.raises(ValueError, match="empty"):
        cj.sweep(cfg, seqs, num_states=[], seeds=[0])
    with pytest.raises(ValueError, match="repeated"):
        cj.sweep(cfg, seqs, num_states=[2, 2], seeds=[0])
    with pytest.raises(ValueError, match="larger than the"):
        cj.sweep(cfg, seqs[:1], num_states=[2, 20], seeds=[0])
    with pytest.raises(ValueError, match="features"):
        cj.sweep(cfg, seqs, num_states=[2], seeds=[0], held_out=[rng.normal(size=(4, 2))])


# hidden_layers=2: no zero-size hidden-layer arrays (a suspected trigger of an XLA CPU compiler segfault seen in this test).
SMALL = {"num_layers": 2, "hidden_width": 8, "hidden_layers": 2, "m_step_steps": 2, "num_components": 2}


def small_config(cls):
    """A small config of a registered kind: num_states and max_iters, and small flows where it has such fields."""
    import dataclasses

    names = {f.name for f in dataclasses.fields(cls)}
    return cls(num_states=3, max_iters=2, **{k: v for k, v in SMALL.items() if k in names})


@pytest.mark.parametrize("config_cls", list(emissions._REGISTRY), ids=lambda c: c.__name__)
def test_padding_a_model_to_more_state_slots_is_undone_by_selecting_them(config_cls, rng):
    seqs = ramp_sequences(rng, count=4, dim=2)
    model = cj.fit(small_config(config_cls).replace(num_states=2, max_iters=2), seqs)
    padded = pad_states(model, 5)
    assert padded.num_states == 5 and np.asarray(padded.state_mask).tolist() == [True, True, False, False, False]
    assert all(np.all(np.isfinite(np.asarray(a))) for a in jax.tree_util.tree_leaves(padded.emission))
    np.testing.assert_allclose(cj.log_likelihood(padded, seqs), cj.log_likelihood(model, seqs), rtol=1e-6)
    jax.tree_util.tree_map(np.testing.assert_array_equal, select_states(padded, 2), model)


@pytest.mark.parametrize("config_cls", list(emissions._REGISTRY), ids=lambda c: c.__name__)
def test_sweep_member_extraction_for_every_registered_kind(config_cls, rng, tmp_path):
    seqs = ramp_sequences(rng, count=6)
    cfg = small_config(config_cls)
    res = cj.sweep(cfg, seqs, num_states=[2, 3], seeds=[0])
    cj.save(res, tmp_path / "sweep")
    loaded = cj.load(tmp_path / "sweep")
    for a, b in zip(jax.tree_util.tree_leaves(loaded), jax.tree_util.tree_leaves(res)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    padded = res.padded_model(num_states=2, seed=0)
    member = res.model(num_states=2, seed=0)
    assert member.num_states == 2 and member.config.num_states == 2
    np.testing.assert_allclose(
        np.asarray(cj.log_likelihood(member, seqs)), np.asarray(cj.log_likelihood(padded, seqs)), rtol=1e-4, atol=1e-3
    )
    np.testing.assert_allclose(np.asarray(cj.log_likelihood(member, seqs)).mean(), float(res.train_log_likelihood[0, 0]), rtol=1e-4)


@pytest.mark.parametrize("config_cls", list(emissions._REGISTRY), ids=lambda c: c.__name__)
def test_every_member_equals_its_own_fit_for_every_kind(config_cls, x64, rng):
    """Member (K, s) is cj.fit(cfg.replace(num_states=K), key=PRNGKey(s)): flows draw each state's
    initial weights from fold_in(key, state), so padding to K_max does not change the start."""
    seqs = ramp_sequences(rng, count=6)
    cfg = small_config(config_cls).replace(max_iters=8)
    res = cj.sweep(cfg, seqs, num_states=[2, 3], seeds=[0, 1])
    for k in (2, 3):
        for seed in (0, 1):
            alone = cj.fit(cfg.replace(num_states=k), seqs, key=jax.random.PRNGKey(seed))
            member = res.model(num_states=k, seed=seed)
            np.testing.assert_allclose(cj.log_likelihood(member, seqs), cj.log_likelihood(alone, seqs), rtol=1e-6)
            assert int(member.info.iterations) == int(alone.info.iterations)


SHARDED_SCRIPT = textwrap.dedent(
    """
    import json, jax, numpy as np
    import cflow_jax as cj
    jax.config.update("jax_enable_x64", True)
    assert jax.device_count() == 4, jax.devices()
    rng = np.random.default_rng(0)
    seqs = [rng.normal(size=(n, 3)) + np.linspace(0, 4, n)[:, None] for n in rng.integers(4, 9, size=12)]
    cfg = cj.GaussianHMMConfig(num_states=3, max_iters=40, tol=1e-4, init="kmeans")
    kw = dict(num_states=[2, 3, 4], seeds=[0, 1], held_out=seqs[:3])  # 6 members: padded to 8
    one = cj.sweep(cfg, seqs, **kw)
    four = cj.sweep(cfg, seqs, devices=jax.devices(), **kw)
    def d(a, b):
        a, b = np.asarray(a, float), np.asarray(b, float)
        assert a.shape == b.shape and np.array_equal(np.isnan(a), np.isnan(b))
        return 0.0 if np.all(np.isnan(a)) else float(np.nanmax(np.abs(a - b)))
    diff = max(d(a, b) for a, b in zip(jax.tree_util.tree_leaves(one), jax.tree_util.tree_leaves(four)))
    print(json.dumps({"diff": diff, "iters": np.asarray(four.iterations).tolist(),
                      "iters_one": np.asarray(one.iterations).tolist(),
                      "shape": list(four.train_log_likelihood.shape)}))
    """
)


def test_sharded_sweep_equals_single_device():
    # A subprocess, not chex.set_n_cpu_devices: that flag must be set before jax initialises its
    # backends, which the first test of this worker has long done; forcing 4 devices for the whole
    # suite would change every other test's default device layout.
    env = dict(os.environ, XLA_FLAGS=f"{os.environ.get('XLA_FLAGS', '')} --xla_force_host_platform_device_count=4".strip(), JAX_PLATFORMS="cpu")
    out = subprocess.run([sys.executable, "-c", SHARDED_SCRIPT], env=env, capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr[-3000:]
    got = json.loads(out.stdout.strip().splitlines()[-1])
    assert got["shape"] == [3, 2]
    assert got["iters"] == got["iters_one"]
    assert got["diff"] < 1e-9, got


def test_flow_sweeps_loop_over_members_on_cpu_and_both_strategies_agree(x64, rng):
    from cflow_jax.fitting.sweep import default_strategy

    seqs = ramp_sequences(rng, count=6)
    cfg = small_config(cj.CFlowHMMConfig).replace(max_iters=6, capacity="fixed")
    assert default_strategy(cfg) == "loop" and default_strategy(cj.GaussianHMMConfig(num_states=3)) == "vmap"
    assert default_strategy(cfg, devices=jax.devices()) == "vmap"
    kw = dict(num_states=[2, 3], seeds=[0, 1], held_out=seqs[:2])
    loop, batched = cj.sweep(cfg, seqs, strategy="loop", **kw), cj.sweep(cfg, seqs, strategy="vmap", **kw)
    np.testing.assert_array_equal(np.asarray(loop.iterations), np.asarray(batched.iterations))
    assert_trees_close(loop.models, batched.models, rtol=1e-8, atol=1e-10)
    np.testing.assert_allclose(np.asarray(loop.held_out_log_likelihood), np.asarray(batched.held_out_log_likelihood), rtol=1e-9)
    alone = cj.fit(cfg.replace(num_states=2), seqs, key=jax.random.PRNGKey(1))  # a member is still its own fit
    member = loop.model(num_states=2, seed=1)
    np.testing.assert_allclose(cj.log_likelihood(member, seqs), cj.log_likelihood(alone, seqs), rtol=1e-6)
    assert int(member.info.iterations) == int(alone.info.iterations)
    with pytest.raises(ValueError, match="strategy must be"):
        cj.sweep(cfg, seqs, strategy="threads", **kw)
    with pytest.raises(ValueError, match="default device"):
        cj.sweep(cfg, seqs, strategy="loop", devices=jax.devices(), **kw)
