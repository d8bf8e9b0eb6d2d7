"""Cost at a realistic size: one goal model per skill, 9 skills x 30 demonstrations of 12-D keyframes.

    .venv/bin/python benchmarks/bench_realistic.py [--repeats 3] [--skills 9] [--demos 30] [--library DIR ...] [--out F.json]

The data are LASA shapes stacked to 12-D: skill s is the three shapes ``LASA_SHAPES[3s:3s+3]``
side by side (position and velocity of each, 4 + 4 + 4 dimensions). A sequence draws one of
the 7 recorded demonstrations of each shape, 16-24 keyframes at sample times shared by the
three (first and last sample always kept) and a little noise (1 % of each dimension's spread).
Every skill has ``--demos`` training sequences and as many held out.

Every row is a fresh process with the compilation cache off (cold: compilation included), data
building excluded; it fits one model per skill for one kind, the default config of that kind
(``cj.GaussianHMMConfig(num_states=K)``, ``cj.CFlowHMMConfig(num_states=K)``: capacity="auto",
no demo ids, so every sequence is its own demonstration). It reports the seconds to fit all
skills, the held-out log-likelihood per keyframe (mean over skills of each skill's own model
on its held-out sequences) and the held-out accuracy of classifying each sequence by the model
that scores it highest. Rows alternate (Gaussian, C-FlowHMM, ...) so both see the same load;
the ratio to read is C-FlowHMM seconds / Gaussian seconds (of the medians, and the median of
each repeat's own ratio). ``--library DIR`` (repeatable) times the cflow_jax found under DIR
instead of this checkout (e.g. an older commit unpacked with ``git archive``), each library in
the same run, its rows beside this checkout's; the data always come from this script.
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import _timing  # noqa: E402

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
KINDS = ("gaussian", "cflow")
SHAPES_PER_SKILL = 3
KEYFRAMES = (16, 24)
NOISE = 0.01


def skill_sequences(skill: int, count: int, rng: np.random.Generator) -> list:
    """``count`` (T, 12) keyframe sequences of one skill (see the module docstring)."""
    from cflow_jax.data.lasa import LASA_SHAPES, load_lasa_trajectories

    shapes = LASA_SHAPES[SHAPES_PER_SKILL * skill: SHAPES_PER_SKILL * (skill + 1)]
    trajectories = [load_lasa_trajectories(name) for name in shapes]  # each (7, 1000, 4)
    spread = np.concatenate([t.reshape(-1, t.shape[-1]).std(0) for t in trajectories])
    num_samples = trajectories[0].shape[1]
    out = []
    for _ in range(count):
        length = int(rng.integers(KEYFRAMES[0], KEYFRAMES[1] + 1))
        inner = np.sort(rng.choice(np.arange(1, num_samples - 1), size=length - 2, replace=False))
        times = np.concatenate([[0], inner, [num_samples - 1]])
        parts = [t[rng.integers(t.shape[0]), times] for t in trajectories]
        x = np.concatenate(parts, axis=-1)
        out.append(x + NOISE * spread * rng.standard_normal(x.shape))
    return out


def data(num_skills: int, num_demos: int) -> tuple[list, list]:
    """(train, test): per skill, lists of ``num_demos`` sequences each."""
    rng = np.random.default_rng(0)
    train, test = [], []
    for s in range(num_skills):
        seqs = skill_sequences(s, 2 * num_demos, rng)
        train.append(seqs[:num_demos])
        test.append(seqs[num_demos:])
    return train, test


def worker(kind: str, num_skills: int, num_demos: int, num_states: int) -> dict:
    import jax

    import cflow_jax as cj

    train, test = data(num_skills, num_demos)
    cfg = cj.CFlowHMMConfig(num_states=num_states) if kind == "cflow" else cj.GaussianHMMConfig(num_states=num_states)
    models, seconds, chosen = [], [], []
    start = time.perf_counter()
    for s in range(num_skills):
        t0 = time.perf_counter()
        model = cj.fit(cfg, train[s], key=0)
        jax.block_until_ready(model.log_initial)
        seconds.append(time.perf_counter() - t0)
        models.append(model)
        capacity = getattr(model.info, "capacity", None)
        if capacity is not None:
            chosen.append(int(capacity.chosen))
    total = time.perf_counter() - start
    held_out, correct, count = [], 0, 0
    for s in range(num_skills):
        demos = cj.Demos.from_sequences(test[s])
        scores = np.stack([np.asarray(cj.log_likelihood(m, demos)) for m in models])  # (skills, R)
        keyframes = float(np.sum(np.asarray(demos.lengths)))
        held_out.append(float(scores[s].sum()) / keyframes)
        correct += int(np.sum(np.argmax(scores, axis=0) == s))
        count += scores.shape[1]
    return {"fit_s": total, "per_skill_s": seconds, "held_out": float(np.mean(held_out)), "held_out_per_skill": held_out,
            "accuracy": correct / count, "chosen": chosen}


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--skills", type=int, default=9)
    p.add_argument("--demos", type=int, default=30, help="training sequences per skill (as many held out)")
    p.add_argument("--num-states", type=int, default=5)
    p.add_argument("--kinds", default=",".join(KINDS), help="comma-separated, from gaussian,cflow")
    p.add_argument("--library", action="append", default=None, help="a directory holding the cflow_jax package to time (repeatable)")
    p.add_argument("--out", default=None, help="write the runs and medians as JSON here")
    p.add_argument("--worker", nargs=4, help=argparse.SUPPRESS)
    args = p.parse_args()
    if args.worker:
        kind, *numbers = args.worker
        _timing.emit(worker(kind, *map(int, numbers)))
        return
    kinds = tuple(args.kinds.split(","))
    libraries = args.library or [ROOT]
    rows = [(lib, kind) for lib in libraries for kind in kinds]
    runs = {row: [] for row in rows}
    for r in range(args.repeats):
        for lib, kind in rows:
            env = {"PYTHONPATH": os.pathsep.join([os.path.abspath(lib), os.path.dirname(os.path.abspath(__file__))]),
                   "CFLOW_JAX_CACHE_DIR": "off", "JAX_PLATFORMS": os.environ.get("JAX_PLATFORMS", "cpu")}
            out = _timing.spawn_self(__file__, [kind, args.skills, args.demos, args.num_states], timeout=7200, env=env)
            if "error" in out:
                raise SystemExit(f"{lib} {kind}: {out['error']}")
            runs[(lib, kind)].append(out)
            print(f"repeat {r}: {lib} {kind} {out['fit_s']:.1f} s, held out {out['held_out']:.3f} nats/kf, "
                  f"accuracy {out['accuracy']:.4f}{', levels ' + str(out['chosen']) if out['chosen'] else ''}", flush=True)
    print(f"\n{args.skills} skills x {args.demos} demos of 12-D keyframes (LASA shapes stacked), K={args.num_states}, "
          f"one model per skill, fresh processes, cache off, medians of {args.repeats}")
    print("| library | model | fit, all skills, cold | / Gaussian's | median of the repeats' ratios | held out (nats/kf) | accuracy |")
    print("|---|---|---|---|---|---|---|")
    med = {row: statistics.median(o["fit_s"] for o in rs) for row, rs in runs.items()}
    for lib, kind in rows:
        rs, gauss = runs[(lib, kind)], runs.get((lib, "gaussian"))
        ratio = paired = float("nan")
        if gauss:
            ratio = med[(lib, kind)] / med[(lib, "gaussian")]
            paired = statistics.median(c["fit_s"] / g["fit_s"] for g, c in zip(gauss, rs))
        held = statistics.median(o["held_out"] for o in rs)
        acc = statistics.median(o["accuracy"] for o in rs)
        print(f"| {lib} | {kind} | {med[(lib, kind)]:.1f} s | {ratio:.2f}x | {paired:.2f}x | {held:.3f} | {acc:.4f} |")
    info = _timing.machine_info()
    print(info)
    if args.out:
        _timing.write_json(args.out, {"runs": {f"{lib} {kind}": v for (lib, kind), v in runs.items()},
                                      "medians_s": {f"{lib} {kind}": v for (lib, kind), v in med.items()}, "machine": info, "args": vars(args)})


if __name__ == "__main__":
    main()
