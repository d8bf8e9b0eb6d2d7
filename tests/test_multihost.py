"""The README's multi-host promise: two processes on localhost (jax.distributed, CPU collectives
"gloo", 2 forced host devices each) run the same cj.sweep(..., devices=jax.devices()) and every
process gets the single-process result (float64), for the Gaussian HMM and the C-FlowHMM."""

import json
import os
import socket
import subprocess
import sys
import textwrap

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

    def diff(a, b):
        a, b = np.asarray(a, float), np.asarray(b, float)
        assert a.shape == b.shape and np.array_equal(np.isnan(a), np.isnan(b))
        return 0.0 if np.all(np.isnan(a)) else float(np.nanmax(np.abs(a - b)))

    out = {"process": jax.process_index()}
    for name, cfg in configs.items():
        kw = dict(num_states=[2, 3], seeds=[0, 1, 2])  # 6 members over 4 devices: padded to 8
        hosts = cj.sweep(cfg, seqs, devices=jax.devices(), **kw)
        alone = cj.sweep(cfg, seqs, **kw)
        out[name] = max(diff(a, b) for a, b in zip(jax.tree_util.tree_leaves(alone), jax.tree_util.tree_leaves(hosts)))
    print(json.dumps(out))
    """
)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.slow
def test_two_processes_get_the_single_process_sweep():
    port = _free_port()
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=2", JAX_PLATFORMS="cpu")
    procs = [
        subprocess.Popen([sys.executable, "-c", WORKER, str(i), str(port)], env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        for i in range(2)
    ]
    results = []
    for p in procs:
        out, err = p.communicate(timeout=600)
        assert p.returncode == 0, err[-3000:]
        results.append(json.loads(out.strip().splitlines()[-1]))
    assert sorted(r["process"] for r in results) == [0, 1]
    for r in results:
        assert r["gaussian"] < 1e-9 and r["cflow"] < 1e-9, r
