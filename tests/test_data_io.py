"""Round trips and error messages of cflow_jax.data.io."""

import numpy as np
import pytest

from cflow_jax.data.demos import Demos
from cflow_jax.data.io import load_csv, load_npz, save_csv, save_npz


@pytest.fixture
def demos():
    rng = np.random.default_rng(0)
    return Demos.from_sequences([rng.normal(size=(n, 3)) * 10 ** rng.uniform(-3, 3) for n in (4, 1, 6, 2)])


def _same(a: Demos, b: Demos):
    np.testing.assert_array_equal(np.asarray(a.lengths), np.asarray(b.lengths))
    assert a.x.shape == b.x.shape and a.x.dtype == b.x.dtype
    np.testing.assert_array_equal(np.asarray(a.x), np.asarray(b.x))  # bit-exact, padding included


def test_npz_round_trip_with_labels(tmp_path, demos):
    path = tmp_path / "demos.npz"
    save_npz(demos, path, labels=np.array([1, 0, 1, 1]))
    back, ids, labels = load_npz(path)
    assert ids.tolist() == [0, 1, 2, 3]
    _same(demos, back)
    np.testing.assert_array_equal(labels, [1, 0, 1, 1])


def test_npz_round_trip_string_labels_and_none(tmp_path, demos):
    save_npz(demos, tmp_path / "a.npz", labels=["ok", "nm", "ok", "rev"])
    _, _, labels = load_npz(tmp_path / "a.npz")
    assert labels.tolist() == ["ok", "nm", "ok", "rev"]
    save_npz(demos, tmp_path / "b.npz")
    back, _, labels = load_npz(tmp_path / "b.npz")
    assert labels is None
    _same(demos, back)


def test_npz_errors(tmp_path, demos):
    with pytest.raises((FileNotFoundError, ValueError)):
        load_npz(tmp_path / "missing.npz")
    with pytest.raises(ValueError, match="labels"):
        save_npz(demos, tmp_path / "x.npz", labels=[0, 1])
    np.savez(tmp_path / "bad.npz", x=np.zeros((2, 3, 1)))
    with pytest.raises(ValueError, match="lengths"):
        load_npz(tmp_path / "bad.npz")


def test_csv_round_trip(tmp_path, demos):
    path = tmp_path / "demos.csv"
    save_csv(demos, path, labels=[1, 0, 0, 1], demo_ids=[10, 3, 7, 5], feature_names=["px", "py", "g"])
    back, ids, labels = load_csv(path)
    _same(demos, back)
    np.testing.assert_array_equal(ids, [10, 3, 7, 5])
    np.testing.assert_array_equal(labels, [1, 0, 0, 1])
    header = path.read_text().splitlines()[0]
    assert header == "demo_id,keyframe,px,py,g,label"
    assert len(path.read_text().splitlines()) == 1 + 4 + 1 + 6 + 2


def test_csv_defaults_and_string_labels(tmp_path, demos):
    path = tmp_path / "d.csv"
    save_csv(demos, path, labels=["a", "b", "a", "c"])
    back, ids, labels = load_csv(path)
    _same(demos, back)
    assert path.read_text().splitlines()[0] == "demo_id,keyframe,f0,f1,f2,label"
    np.testing.assert_array_equal(ids, np.arange(4))
    assert labels.tolist() == ["a", "b", "a", "c"]
    save_csv(demos, tmp_path / "n.csv")
    assert load_csv(tmp_path / "n.csv")[2] is None


def test_csv_rows_sorted_by_keyframe(tmp_path):
    path = tmp_path / "shuffled.csv"
    path.write_text("demo_id,keyframe,a,b\nx,2,5,6\ny,0,9,9\nx,0,1,2\nx,1,3,4\n")
    demos, ids, labels = load_csv(path)
    assert ids.tolist() == ["x", "y"] and labels is None
    np.testing.assert_array_equal(np.asarray(demos.lengths), [3, 1])
    np.testing.assert_array_equal(np.asarray(demos.x[0]), [[1, 2], [3, 4], [5, 6]])
    np.testing.assert_array_equal(np.asarray(demos.x[1]), [[9, 9], [0, 0], [0, 0]])


@pytest.mark.parametrize(
    "text, match",
    [
        ("keyframe,f0\n0,1\n", "missing column"),
        ("demo_id,f0\n0,1\n", "missing column"),
        ("demo_id,keyframe\n0,0\n", "no feature columns"),
        ("demo_id,keyframe,f0\n0,0,1\n0,1,nan\n", "NaN"),
        ("demo_id,keyframe,f0\n0,0,1\n0,1,abc\n", "not numeric"),
        ("demo_id,keyframe,f0\n0,0,1\n0,0,2\n", "repeats keyframe"),
        ("demo_id,keyframe,f0\n0,0,1\n0,1\n", "fields"),
        ("demo_id,keyframe,f0,label\n0,0,1,a\n0,1,2,b\n", "different labels"),
        ("demo_id,keyframe,f0\n", "no keyframe rows"),
    ],
)
def test_csv_errors(tmp_path, text, match):
    path = tmp_path / "bad.csv"
    path.write_text(text)
    with pytest.raises(ValueError, match=match):
        load_csv(path)


def test_csv_missing_file_and_bad_save_arguments(tmp_path, demos):
    with pytest.raises((FileNotFoundError, ValueError)):
        load_csv(tmp_path / "nope.csv")
    with pytest.raises(ValueError, match="feature_names"):
        save_csv(demos, tmp_path / "a.csv", feature_names=["a", "b"])
    with pytest.raises(ValueError, match="distinct"):
        save_csv(demos, tmp_path / "a.csv", demo_ids=[1, 1, 2, 3])


@pytest.mark.parametrize("spelling", ["label", "Label", "labels", "LABEL", " Labels "])
def test_label_header_spellings_are_the_label_column(tmp_path, spelling):
    path = tmp_path / "d.csv"
    path.write_text(f"Demo_ID,Keyframe,a,b,{spelling}\n0,0,1,2,1\n0,1,3,4,1\n1,0,5,6,0\n")
    demos, ids, labels = load_csv(path)
    assert demos.num_features == 2  # the label is not read as a feature
    assert ids.tolist() == [0, 1] and labels.tolist() == [1, 0]


def test_group_column_round_trip_and_read_demos(tmp_path, demos):
    from cflow_jax.data.io import read_demos

    save_csv(demos, tmp_path / "g.csv", labels=[1, 0, 1, 0], demo_ids=[10, 11, 12, 13], groups=["a", "a", "b", "b"])
    assert (tmp_path / "g.csv").read_text().splitlines()[0] == "demo_id,keyframe,f0,f1,f2,label,group"
    table = read_demos(tmp_path / "g.csv")
    _same(demos, table.demos)
    assert table.demo_ids.tolist() == [10, 11, 12, 13] and table.labels.tolist() == [1, 0, 1, 0]
    assert table.groups.tolist() == ["a", "a", "b", "b"]
    assert load_csv(tmp_path / "g.csv")[0].num_features == 3
    save_npz(demos, tmp_path / "g.npz", labels=[1, 0, 1, 0], demo_ids=[10, 11, 12, 13], groups=[0, 0, 1, 1])
    table = read_demos(tmp_path / "g.npz")
    _same(demos, table.demos)
    assert table.demo_ids.tolist() == [10, 11, 12, 13] and table.groups.tolist() == [0, 0, 1, 1]
    save_npz(demos, tmp_path / "plain.npz")
    table = read_demos(tmp_path / "plain.npz")
    assert table.demo_ids.tolist() == [0, 1, 2, 3] and table.labels is None and table.groups is None
    with pytest.raises(ValueError, match=".npz or .csv"):
        read_demos(tmp_path / "d.txt")


def test_a_column_spelled_twice_and_reserved_feature_names_are_errors(tmp_path, demos):
    path = tmp_path / "twice.csv"
    path.write_text("demo_id,keyframe,a,label,Labels\n0,0,1,1,1\n")
    with pytest.raises(ValueError, match="both name the label column"):
        load_csv(path)
    with pytest.raises(ValueError, match="feature_names"):
        save_csv(demos, tmp_path / "x.csv", feature_names=["a", "Label", "c"])
    path = tmp_path / "groups.csv"
    path.write_text("demo_id,keyframe,a,group\n0,0,1,x\n0,1,2,y\n")
    with pytest.raises(ValueError, match="different groups"):
        load_csv(path)


def test_every_loader_sets_the_demonstration_ids_and_saving_keeps_them(tmp_path, demos):
    save_csv(demos, tmp_path / "g.csv", demo_ids=[10, 11, 12, 13], groups=["a", "a", "b", "b"])
    assert load_csv(tmp_path / "g.csv")[0].ids.tolist() == ["a", "a", "b", "b"]
    save_csv(demos, tmp_path / "plain.csv", demo_ids=[10, 11, 12, 13])
    assert load_csv(tmp_path / "plain.csv")[0].ids.tolist() == [10, 11, 12, 13]  # no group column: each its own
    save_npz(demos, tmp_path / "g.npz", groups=[5, 5, 6, 6])
    back = load_npz(tmp_path / "g.npz")[0]
    assert back.ids.tolist() == [5, 5, 6, 6]
    save_npz(back, tmp_path / "again.npz")  # Demos.ids are written as the groups
    assert load_npz(tmp_path / "again.npz")[0].ids.tolist() == [5, 5, 6, 6]
    save_csv(back[1:], tmp_path / "again.csv")
    assert load_csv(tmp_path / "again.csv")[0].ids.tolist() == [5, 6, 6]
    assert load_npz(tmp_path / "g.npz")[0][2:].ids.tolist() == [6, 6]
    save_csv(demos.to_sequences(), tmp_path / "list.csv")  # a list of arrays has no ids: no group column
    assert load_csv(tmp_path / "list.csv")[0].ids.tolist() == [0, 1, 2, 3]


def test_load_labelled_gives_the_lasa_container(tmp_path, demos):
    import jax

    import cflow_jax as cj

    many = demos.concatenate(demos).concatenate(demos)  # 12 sequences
    groups = np.repeat(["d0", "d1", "d2", "d3", "d4", "d5"], 2)
    labels = np.tile(["success", "near-miss"], 6)
    save_csv(many, tmp_path / "runs.csv", labels=labels, groups=groups)
    data = cj.load_labelled(tmp_path / "runs.csv")
    assert isinstance(data, cj.datasets.LasaKeyframes) and data.shape == "runs"
    assert data.success_ids.tolist() == [f"d{i}" for i in range(6)] == data.near_miss_ids.tolist()
    np.testing.assert_array_equal(data.success.ids, data.success_ids)
    np.testing.assert_array_equal(np.asarray(data.near_miss.x), np.asarray(many.x)[1::2])
    train, test = cj.datasets.train_test_split(data, jax.random.PRNGKey(0), train_fraction=0.5)
    assert set(train.success_ids) == set(train.near_miss_ids) and len(set(train.success_ids)) == 3
    assert not set(train.near_miss_ids) & set(test.near_miss_ids)
    # without a group column every sequence is its own demonstration; failures split among themselves
    save_npz(many, tmp_path / "runs.npz", labels=np.tile([1, 0], 6), demo_ids=np.arange(12))
    data = cj.load_labelled(tmp_path / "runs.npz")
    assert data.success_ids.tolist() == [0, 2, 4, 6, 8, 10] and data.near_miss_ids.tolist() == [1, 3, 5, 7, 9, 11]
    train, test = cj.datasets.train_test_split(data, jax.random.PRNGKey(0), train_fraction=0.5)
    assert len(train.success) == len(train.near_miss) == 3 and len(test.near_miss) == 3
    save_csv(demos, tmp_path / "unlabelled.csv")
    with pytest.raises(ValueError, match="no label column"):
        cj.load_labelled(tmp_path / "unlabelled.csv")
    save_csv(demos, tmp_path / "all_good.csv", labels=[1, 1, 1, 1])
    with pytest.raises(ValueError, match=r"no failure \(label 0\)"):
        cj.load_labelled(tmp_path / "all_good.csv")
    save_csv(demos, tmp_path / "odd.csv", labels=[1, 0, "maybe", 1])
    with pytest.raises(ValueError, match="neither success nor failure"):
        cj.load_labelled(tmp_path / "odd.csv")
