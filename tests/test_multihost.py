"""The README's multi-host promise: two processes on localhost (jax.distributed, CPU collectives
"gloo", 2 forced host devices each) run the same cj.sweep(..., devices=jax.devices()) and every
process gets the single-process result (float64), for the Gaussian HMM and the C-FlowHMM."""

import json
import os
import socket
import subprocess
import sys
import textwrap

import numpy as np
import pytest

WORKER = textwrap.dedent(
    """
    import json, sys
    import jax
    jax.config.update("jax_enable_x64", True)
    jax.config.update("jax_cpu_collectives_implementation", "gloo")
    jax.distributed.initialize(coordinator_address=f"127.0.0.1:{sys.argv[2]}", num_processes=2, process_id=int(sys.argv[1]))
    import numpy as np
    import cflow_jax as cj
    assert jax.device_count() == 4 and jax.local_device_count() == 2, jax.devices()
    rng = np.random.default_rng(0)
    seqs = [rng.normal(size=(n, 2)) + np.linspace(0, 4, n)[:, None] for n in rng.integers(4, 9, size=8)]
    configs = {
        "gaussian": cj.GaussianHMMConfig(num_states=3, max_iters=20, init="kmeans"),
        "cflow": cj.CFlowHMMConfig(num_states=3, max_iters=6, num_layers=2, hidden_width=8, hidden_layers=1,
                                   m_step_steps=5, capacity="fixed"),
    }

    process = jax.process_index()
    for name, cfg in configs.items():
        kw = dict(num_states=[2, 3], seeds=[0, 1, 2])  # 6 members over 4 devices: padded to 8
        hosts = cj.sweep(cfg, seqs, devices=jax.devices(), **kw)
        np.savez(f"{sys.argv[3]}/hosts_{process}_{name}.npz", *map(np.asarray, jax.tree_util.tree_leaves(hosts)))
        if process == 0:  # the single-process sweep, once
            alone = cj.sweep(cfg, seqs, **kw)
            np.savez(f"{sys.argv[3]}/alone_{name}.npz", *map(np.asarray, jax.tree_util.tree_leaves(alone)))
    print(json.dumps({"process": process}))
    """
)


def _leaves(path):
    with np.load(path) as f:
        return [f[f"arr_{i}"] for i in range(len(f.files))]


def _max_diff(alone, hosts) -> float:
    assert len(alone) == len(hosts)
    worst = 0.0
    for a, b in zip(alone, hosts):
        a, b = np.asarray(a, float), np.asarray(b, float)
        assert a.shape == b.shape and np.array_equal(np.isnan(a), np.isnan(b))
        finite = np.isfinite(a)  # NaN in the same places (padded state slots), -inf the same
        np.testing.assert_array_equal(a[~finite], b[~finite])
        if finite.any():
            worst = max(worst, float(np.max(np.abs(a[finite] - b[finite]))))
    return worst


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.slow
def test_two_processes_get_the_single_process_sweep(tmp_path):
    port = _free_port()
    env = dict(os.environ, XLA_FLAGS=f"{os.environ.get('XLA_FLAGS', '')} --xla_force_host_platform_device_count=2".strip(), JAX_PLATFORMS="cpu")
    procs = [
        subprocess.Popen([sys.executable, "-c", WORKER, str(i), str(port), str(tmp_path)], env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        for i in range(2)
    ]
    results = []
    for p in procs:
        out, err = p.communicate(timeout=600)
        assert p.returncode == 0, err[-3000:]
        results.append(json.loads(out.strip().splitlines()[-1]))
    assert sorted(r["process"] for r in results) == [0, 1]
    for name in ("gaussian", "cflow"):
        alone = _leaves(tmp_path / f"alone_{name}.npz")
        for process in (0, 1):
            assert _max_diff(alone, _leaves(tmp_path / f"hosts_{process}_{name}.npz")) < 1e-9, (name, process)
