"""Fewer compiled programs per run: bucketed padding of scoring calls, fitting-only settings out of
the scoring programs' keys, and the EM stopping rule as traced values. Each result is checked
against the call that compiles its own program (bit for bit)."""

import copy

import jax
import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

import cflow_jax as cj
from cflow_jax import em
from cflow_jax.data.buckets import bucket, pad_to_buckets
from cflow_jax.emissions import family_of
from cflow_jax.model import hmm
from cflow_jax.monitor.features import features_of

from conftest import SMALL_FLOW


@given(st.integers(1, 100_000))
def test_bucket_is_the_next_size_with_at_most_a_quarter_padding(n):
    b = bucket(n)
    assert b >= n and b == bucket(b)  # a bucket is its own bucket
    assert b == n if n <= 8 else b <= 1.25 * n
    assert bucket(n + 1) >= b  # monotone


def test_buckets_are_few():
    assert len({bucket(n) for n in range(1, 1025)}) == 8 + 4 * 7  # 1..8, then four per doubling up to 1024


def _sequences(seed=0, num=11, dim=3):
    rng = np.random.default_rng(seed)
    return [rng.normal(size=(int(rng.integers(5, 20)), dim)) for _ in range(num)]


@pytest.fixture(scope="module", params=["gaussian", "cflow"])
def fitted(request):
    seqs = _sequences()
    if request.param == "gaussian":
        cfg = cj.GaussianHMMConfig(num_states=4)
    else:
        cfg = cj.CFlowHMMConfig(num_states=3, **{**SMALL_FLOW, "max_iters": 3})
    return cj.fit(cfg, seqs, key=0), seqs


def test_bucketed_scoring_equals_the_unpadded_programs_bit_for_bit(fitted):
    model, seqs = fitted
    d = cj.Demos.from_sequences(seqs)
    padded = pad_to_buckets(d).x.shape
    assert padded[0] > d.x.shape[0] and padded[1] > d.x.shape[1]  # really padded, in both axes
    key = jax.random.PRNGKey(3)
    pairs = [
        (cj.log_likelihood(model, seqs), hmm._log_likelihood(model, d)),
        (cj.log_terminal_probability(model, seqs), hmm._log_terminal_probability(model, d)),
        (cj.posteriors(model, seqs), hmm._smoother(model, d).smoothed),
        (cj.filtered_posteriors(model, seqs), hmm._forward(model, d).filtered),
        (cj.viterbi(model, seqs), hmm._viterbi(model, d)),
        (cj.sample_states(model, seqs, key), hmm._sample_posterior(model, d, jax.random.split(key, len(seqs)))),
        (cj.monitor_features(model, seqs), features_of(model, None, d, "thesis")),
    ]
    if isinstance(model.config, cj.GaussianHMMConfig):  # the parallel programs (padding does not depend on the emission)
        pairs += [
            (cj.log_likelihood(model, seqs, method="parallel"), hmm._log_likelihood(model, d, method="parallel")),
            (cj.posteriors(model, seqs, method="parallel"), hmm._smoother(model, d, method="parallel").smoothed),
            (cj.filtered_posteriors(model, seqs, method="parallel"), hmm._forward(model, d, method="parallel").filtered),
            (cj.viterbi(model, seqs, method="parallel"), hmm._viterbi(model, d, method="parallel")),
        ]
    for got, want in pairs:
        assert got.shape == want.shape
        np.testing.assert_array_equal(np.asarray(got), np.asarray(want))


def test_other_batch_sizes_in_one_bucket_reuse_the_scoring_program(fitted):
    model, seqs = fitted
    longest_first = sorted(seqs, key=len, reverse=True)  # every batch below has the same T_max
    for first, second in ((longest_first[:9], longest_first[:10]), (longest_first, seqs + seqs[:1])):  # buckets 10 and 12
        cj.log_likelihood(model, first)
        before = hmm._log_likelihood._cache_size()
        assert cj.log_likelihood(model, second).shape == (len(second),)
        assert hmm._log_likelihood._cache_size() == before


def _changed(config, name):
    """config with field ``name`` set to another value of its type (not validated: scoring must not read it)."""
    value = getattr(config, name)
    if isinstance(value, bool):
        new = not value
    elif isinstance(value, int):
        new = value + 1
    elif isinstance(value, float):
        new = 2.0 * value + 0.1
    elif name == "init":
        new = "kmeans" if value == "segments" else "segments"
    elif name == "inference":
        new = "parallel" if value == "sequential" else "sequential"
    elif name == "capacity":
        new = "fixed" if value == "auto" else "auto"
    elif name == "capacity_levels":
        new = value[:2]
    else:
        raise AssertionError(f"no other value for {name}={value!r}")
    out = copy.copy(config)
    object.__setattr__(out, name, new)
    return out


def _program(fn, *args):
    """The traced program of fn(*args): its text and its constants."""
    closed = jax.make_jaxpr(fn)(*args)
    return str(closed.jaxpr), [np.asarray(c) for c in closed.consts]


@pytest.mark.parametrize("config", [cj.GaussianHMMConfig(3), cj.CFlowHMMConfig(3, **SMALL_FLOW), cj.GenHMMConfig(2, num_components=2, **SMALL_FLOW)],
                         ids=["gaussian", "cflow", "genhmm"])
def test_training_fields_are_read_by_no_scoring_function(config):
    # The programs of log_prob, sample and select_states traced with each fitting-only field changed are
    # the same programs (same operations, same constants): scoring cannot depend on those fields.
    model = em.fit(config.replace(max_iters=2), _sequences(num=6), key=1)
    x = np.random.default_rng(2).normal(size=(7, 3)).astype(np.float32)
    family = family_of(model.config)
    key, states = jax.random.PRNGKey(0), jax.numpy.arange(7) % 2

    def programs(cfg):
        return [
            _program(lambda m, x: hmm.emission_log_likes(m, x), model.replace(config=cfg), x),
            _program(lambda p, k, s: family.sample(cfg, p, k, s), model.emission, key, states),
            _program(lambda p: family.select_states(cfg, p, 1), model.emission),
        ]

    want = programs(model.config)
    for name in type(config).TRAINING_FIELDS:
        changed = _changed(model.config, name)
        assert changed != model.config
        for (text, consts), (want_text, want_consts) in zip(programs(changed), want):
            assert text == want_text, name
            assert len(consts) == len(want_consts) and all(np.array_equal(a, b) for a, b in zip(consts, want_consts)), name
    if not isinstance(config, cj.GaussianHMMConfig):  # the check can fail: a field the flows read changes the program
        other = copy.copy(model.config)
        object.__setattr__(other, "activation", "relu")
        assert programs(other)[0][0] != want[0][0]


def test_a_changed_tol_or_fit_info_compiles_no_new_scoring_program(fitted):
    model, seqs = fitted
    cj.log_likelihood(model, seqs)
    cj.monitor_features(model, seqs)
    before = (hmm._log_likelihood._cache_size(), features_of._cache_size())
    other = model.replace(config=model.config.replace(tol=0.5, max_iters=7, pseudo_count=0.3), info=None)
    np.testing.assert_array_equal(np.asarray(cj.log_likelihood(other, seqs)), np.asarray(cj.log_likelihood(model, seqs)))
    cj.monitor_features(other, seqs)
    assert (hmm._log_likelihood._cache_size(), features_of._cache_size()) == before


@pytest.mark.parametrize("changes", [dict(tol=1e-1), dict(tol=0.0, max_iters=30), dict(window=3, patience=2, tol=1e-2)])
def test_the_stopping_rule_is_traced_and_gives_the_fit_of_its_own_program(changes):
    seqs = _sequences(seed=4)
    cj.fit(cj.GaussianHMMConfig(num_states=3, max_iters=30), seqs, key=0)
    before = em._start_and_run_jit._cache_size()
    config = cj.GaussianHMMConfig(num_states=3, max_iters=30, **{k: v for k, v in changes.items() if k != "max_iters"})
    fitted = cj.fit(config, seqs, key=0)
    assert em._start_and_run_jit._cache_size() == before  # same program for every tol, window and patience
    assert fitted.config == config
    # the program with the rule as constants of its own config: the same fit
    d = cj.Demos.from_sequences(seqs)
    own = em._start_and_run_jit(config, jax.random.PRNGKey(0), d.x, d.lengths, *em.fit_standardizer(d))
    assert int(own.info.iterations) == int(fitted.info.iterations) and bool(own.info.converged) == bool(fitted.info.converged)
    np.testing.assert_array_equal(np.asarray(own.info.trace), np.asarray(fitted.info.trace))
    np.testing.assert_array_equal(np.asarray(own.log_transition), np.asarray(fitted.log_transition))


def test_large_batches_keep_their_own_shape():
    from cflow_jax.data.buckets import MAX_PADDED_ELEMENTS

    small = cj.Demos.from_sequences(np.ones((9, 9, 2)))
    large = cj.Demos.from_sequences(np.ones((MAX_PADDED_ELEMENTS // (9 * 4) + 1, 9, 4)))
    assert pad_to_buckets(small).x.shape == (10, 10, 2)
    assert pad_to_buckets(large).x.shape == large.x.shape


def test_fit_programs_compile_with_legacy_emitters_unless_switched_off(tmp_path):
    """CFLOW_JAX_FAST_COMPILE=off gives XLA's default emitters; both compile the same fit up to rounding."""
    import json
    import subprocess
    import sys

    from conftest import users_env

    code = (
        "import json, numpy as np, cflow_jax as cj\n"
        "from cflow_jax._utils import fit_compile as _fit_compile\n"
        "x = np.random.default_rng(0).normal(size=(12, 9, 3)) + np.linspace(0, 3, 9)[None, :, None]\n"
        "m = cj.fit(cj.GaussianHMMConfig(num_states=3, max_iters=10, tol=0.0), x, key=0)\n"
        "print(json.dumps({'options': _fit_compile.FIT_COMPILER_OPTIONS, 'means': np.asarray(m.emission.means).tolist(),"
        " 'trace': np.asarray(m.info.trace).tolist()}))\n"
    )
    runs = {}
    for switch in ("on", "off"):
        # the user's XLA_FLAGS: the tests' own processes turn the fusion emitters off for every program
        env = users_env(CFLOW_JAX_FAST_COMPILE=switch, CFLOW_JAX_CACHE_DIR="off", JAX_PLATFORMS="cpu")
        out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True, cwd=tmp_path)
        runs[switch] = json.loads(out.stdout.strip().splitlines()[-1])
    assert runs["on"]["options"] == {"xla_cpu_use_fusion_emitters": False} and runs["off"]["options"] == {}
    np.testing.assert_allclose(runs["on"]["means"], runs["off"]["means"], rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(runs["on"]["trace"], runs["off"]["trace"], rtol=1e-5)


def test_a_checkpointed_fit_shares_its_chunk_program_across_stopping_rules(tmp_path):
    seqs = _sequences(seed=5)
    cj.fit(cj.GaussianHMMConfig(num_states=3, max_iters=30), seqs, key=0, checkpoint_path=tmp_path / "a", checkpoint_every=4)
    before = em._em_continue_jit._cache_size()
    config = cj.GaussianHMMConfig(num_states=3, max_iters=30, tol=1e-1, window=3, patience=2)
    chunked = cj.fit(config, seqs, key=0, checkpoint_path=tmp_path / "b", checkpoint_every=4)
    assert em._em_continue_jit._cache_size() == before  # the same chunk program for another rule
    assert chunked.config == config and cj.load(tmp_path / "b").model.config == config
    # the rule as constants of its own config, op by op: the same fit (to rounding)
    d = cj.Demos.from_sequences(seqs)
    model, z = em.starting_model(config, d, jax.random.PRNGKey(0), None)
    state = em.em_init(model, z, jax.random.split(jax.random.PRNGKey(0))[1])
    while not bool(em.em_done(state, config)):
        state = em.em_continue(state, z, d.lengths, min(int(state.iteration) + 4, 30))
    own = em.em_result(state)
    assert int(own.info.iterations) == int(chunked.info.iterations) < 30
    np.testing.assert_allclose(np.asarray(own.log_transition), np.asarray(chunked.log_transition), rtol=1e-6, atol=1e-7)


def test_a_sweep_shares_its_program_across_stopping_rules():
    from cflow_jax.fitting import sweep_program

    seqs = _sequences(seed=6)
    cj.sweep(cj.GaussianHMMConfig(num_states=3, max_iters=30), seqs, num_states=(2, 3), seeds=(0,))
    before = len(sweep_program._COMPILED), sum(f._cache_size() for f in sweep_program._COMPILED.values())
    config = cj.GaussianHMMConfig(num_states=3, max_iters=30, tol=1e-1, window=3, patience=2)
    res = cj.sweep(config, seqs, num_states=(2, 3), seeds=(0,))
    assert (len(sweep_program._COMPILED), sum(f._cache_size() for f in sweep_program._COMPILED.values())) == before
    for k in (2, 3):  # each member is still the fit with its own rule
        member, own = res.model(num_states=k, seed=0), cj.fit(config.replace(num_states=k), seqs, key=0)
        assert member.config == own.config
        assert int(member.info.iterations) == int(own.info.iterations) < 30
        np.testing.assert_allclose(np.asarray(member.log_transition), np.asarray(own.log_transition), rtol=1e-5, atol=1e-6)
