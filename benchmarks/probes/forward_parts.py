"""What ``cj.log_likelihood`` spends beyond a hand-written scaled forward scan, part by part.

    .venv/bin/python benchmarks/probes/forward_parts.py [--rounds 21]

The forward problem of ``bench_inference.py`` (N=1000, T=200, D=16, K=9, emissions
included), one process: the whole public call, its jitted program alone, the host-side
input check (as it runs now, on an array already checked, and the full read every call
made before), the emission term and the forward scan alone, each beside the plain
program's own part. Rounds call every row once, in an order rotated each round; the
table gives the first quartile and the median of wall and CPU (process) seconds. CPU
seconds are the steadier figure on a shared machine.
"""

from __future__ import annotations

import argparse
import os
import shutil
import sys
import tempfile
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))  # benchmarks/


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--rounds", type=int, default=21)
    args = p.parse_args()
    os.environ.setdefault("JAX_PLATFORMS", "cpu")
    import jax
    import jax.numpy as jnp
    import numpy as np

    import bench_inference
    import cflow_jax as cj
    from cflow_jax import inference
    from cflow_jax.data.demos import as_demos
    from cflow_jax.model import hmm

    tmp = tempfile.mkdtemp(prefix="probe_forward_")
    path = os.path.join(tmp, "fwd.npz")
    bench_inference.make_data(path, os.path.join(tmp, "em.npz"))
    d = np.load(path)
    model = cj.gaussian_hmm(d["init"], d["trans"], d["means"], d["covs"])
    x = jnp.asarray(d["x"])
    demos = cj.Demos(x=x, lengths=jnp.full((x.shape[0],), x.shape[1], jnp.int32))
    scoring = hmm.scoring_model(model)
    init, trans, means, covs = (jnp.asarray(d[k], jnp.float32) for k in ("init", "trans", "means", "covs"))

    ours_emission = jax.jit(hmm.emission_log_likes)
    log_likes = ours_emission(scoring, x)
    ours_scan = jax.jit(lambda m, ll, n: jax.vmap(inference.log_marginal, in_axes=(None, None, 0, 0))(m.log_initial, m.log_transition, ll, n))
    plain_emission, plain_scan = jax.jit(bench_inference.plain_emission), jax.jit(bench_inference.plain_scan)
    rows = {
        "plain program (emission + scaled scan)": bench_inference._fwd_plain(path),
        "cj.log_likelihood": lambda: cj.log_likelihood(model, demos),
        "its jitted program alone": lambda: hmm._log_likelihood(scoring, demos),
        "as_demos (an array already checked)": lambda: as_demos(demos),
        "full host finiteness check (every call before)": lambda: np.isfinite(np.asarray(demos.x).sum(dtype=np.float64)),
        "plain emission": lambda: plain_emission(means, covs, x),
        "our emission (emission_log_likes)": lambda: ours_emission(scoring, x),
        "plain scaled scan, same log-likelihoods": lambda: plain_scan(init, trans, log_likes),
        "our masked scan, same log-likelihoods": lambda: ours_scan(scoring, log_likes, demos.lengths),
    }
    for fn in rows.values():
        jax.block_until_ready(fn())
    names = list(rows)
    wall, cpu = {n: [] for n in names}, {n: [] for n in names}
    for i in range(args.rounds):
        for n in names[i % len(names):] + names[: i % len(names)]:
            w, c = time.perf_counter(), time.process_time()
            jax.block_until_ready(rows[n]())
            wall[n].append(time.perf_counter() - w)
            cpu[n].append(time.process_time() - c)
    q = lambda v, f: sorted(v)[int(f * (len(v) - 1))] * 1e3
    print(f"{'part':48s} {'wall q25':>9s} {'median':>8s} {'CPU q25':>9s} {'median':>8s}  (ms)")
    for n in names:
        print(f"{n:48s} {q(wall[n], 0.25):9.2f} {q(wall[n], 0.5):8.2f} {q(cpu[n], 0.25):9.2f} {q(cpu[n], 0.5):8.2f}")
    print(f"load average {os.getloadavg()}")
    shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()
