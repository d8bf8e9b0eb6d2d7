"""The data of ``benchmarks/bench_realistic.py`` (cost at a realistic size): what docs/flow_cost.md says they are."""

import importlib.util
from pathlib import Path

import numpy as np

SCRIPT = Path(__file__).resolve().parents[1] / "benchmarks" / "bench_realistic.py"


def _bench():
    spec = importlib.util.spec_from_file_location("bench_realistic", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_skills_are_three_lasa_shapes_side_by_side_in_12_d_deterministic():
    bench = _bench()
    train, test = bench.data(2, 4)
    assert len(train) == len(test) == 2 and all(len(s) == 4 for s in train + test)
    for skill in train + test:
        for seq in skill:
            assert seq.shape[1] == 12 and bench.KEYFRAMES[0] <= seq.shape[0] <= bench.KEYFRAMES[1]
            assert np.all(np.isfinite(seq))
    again, _ = bench.data(2, 4)
    np.testing.assert_array_equal(train[1][3], again[1][3])
    # the skills differ: their first keyframes lie apart beyond the added noise
    starts = [np.mean([s[0] for s in skill], axis=0) for skill in train]
    assert np.linalg.norm(starts[0] - starts[1]) > 1.0
