"""A saved monitor fed from a recorded bag, message by message: the CLI's ``--bag`` replay and the
few lines of a robot callback (docs/robot_data.md) give the same verdicts."""

import io
import json

import numpy as np
import pytest

import cflow_jax as cj
from cflow_jax.cli import main
from test_robot_loaders import positions, robot_bag


@pytest.fixture(scope="module")
def saved_monitor(tmp_path_factory):
    root = tmp_path_factory.mktemp("bag_monitor")
    trajectories = [positions(shift=0.05 * i) for i in range(6)]
    demos = cj.keyframe_demos(trajectories, "pauses")
    model = cj.fit(cj.GaussianHMMConfig(num_states=2, max_iters=20), demos)
    mon = cj.fit_monitor(model, demos, "reversed", cross_fit=False)
    cj.save(mon, root / "mon")
    return root, mon


def callback_verdicts(monitor, bag, topic):
    """What a ROS subscriber's callback does, run on a replayed bag (docs/robot_data.md)."""
    selector = cj.OnlineKeyframes("pauses")
    stream = monitor.stream()
    verdicts = []
    for time, sample in cj.iter_rosbag(bag, topic):  # in a robot: def on_pose(msg): ...
        keyframe = selector.push(sample, time)
        if keyframe is not None:
            verdicts.append(stream.step(keyframe).p_success)
    last = selector.finish()
    if last is not None:
        verdicts.append(stream.step(last).p_success)
    return verdicts


@pytest.mark.filterwarnings("ignore:negatives='reversed'")
def test_a_bag_replayed_through_the_cli_stream_gives_the_callbacks_verdicts(saved_monitor, capsys):
    root, mon = saved_monitor
    bag = robot_bag(root / "run", "mcap", xyz=positions(shift=0.1))
    assert main(["monitor", "--monitor", str(root / "mon"), "--stream", "--bag", str(bag), "--topic", "/pose"]) == 0
    records = [json.loads(line) for line in capsys.readouterr().out.splitlines()]
    expected = callback_verdicts(cj.load(root / "mon"), bag, "/pose")
    assert len(records) == len(expected) >= 3  # the start, the pause, the end
    assert [r["keyframe"] for r in records] == list(range(len(records)))
    np.testing.assert_allclose([r["p_success"] for r in records], expected, atol=1e-6)
    assert records[-1]["time"] == pytest.approx(1.0 + 0.01 * (len(positions()) - 1))
    # the whole execution's verdict: the stream's last p_success is the monitor's on its keyframes
    keyframes = cj.keyframe_demos([positions(shift=0.1)], "pauses")
    assert len(keyframes.to_sequences()[0]) == len(records)
    np.testing.assert_allclose(records[-1]["p_success"], mon.predict_proba(keyframes)[0], atol=1e-5)


def test_the_replays_stated_default_is_the_codes():
    from cflow_jax.cli import build_parser
    from cflow_jax.data.keyframes import DEFAULT_KEYFRAME_METHOD

    monitor = build_parser()._subparsers._group_actions[0].choices["monitor"]
    (option,) = [a for a in monitor._actions if "--keyframes" in a.option_strings]
    assert f"'{DEFAULT_KEYFRAME_METHOD}' (the default" in option.help


def test_bag_replay_errors_name_the_option(saved_monitor, tmp_path, capsys):
    root, _ = saved_monitor
    bag = robot_bag(tmp_path / "run", "ros1")
    base = ["monitor", "--monitor", str(root / "mon"), "--stream", "--bag", str(bag)]
    for extra, expected in (([], "--bag needs --topic"), (["--topic", "/nowhere"], "/pose"),
                            (["--topic", "/pose", "--keyframes", "every:0"], "--keyframes takes")):
        with pytest.raises(SystemExit) as e:
            main(base + extra)
        assert expected in str(e.value.code)
