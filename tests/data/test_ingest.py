"""`lssm import`'s library: round trips of panda-sim and drone-sim episodes through every log
format, the episode cuts, the hold-the-last-command rule and bad logs."""

import csv
import dataclasses

import numpy as np
import pytest

from lssm_cli.config import ActionDim, RobotConfig, SensorStream
from lssm_cli.config.ingest import EpisodeCut, ImportMapping
from lssm_cli.control.runtime import make_collection_policy
from lssm_cli.data.ingest import import_log
from lssm_cli.data.ingest.writers import write_bag, write_csv, write_lerobot
from lssm_cli.envs import default_robot_config, make_env
from lssm_cli.errors import ConfigError, DatasetError
from lssm_cli.run.collect import episode_seeds, run_episode


def _record(env_id, policy, **kw):
    robot = default_robot_config(env_id)
    env = make_env(env_id, **kw)
    pol = make_collection_policy(policy, robot)
    eps = [run_episode(env, pol, *episode_seeds(7, i)) for i in range(2)]
    env.close()
    return robot, eps


@pytest.fixture(scope="module")
def drone():
    """Two 0.5 s drone-sim PID flights: native-rate 9 ms streams, 8 commands per step."""
    return _record("drone-sim", "pid", episode_seconds=0.5)


@pytest.fixture(scope="module")
def panda():
    """Two 6-step panda-sim episodes, one observation per step, no measurements."""
    return _record("panda-sim", "random", episode_steps=6)


WRITERS = {
    "rosbag2-sqlite3": lambda eps, robot, d, ticks: (d / "bag", write_bag(eps, robot, d / "bag", storage="sqlite3", ticks=ticks)),
    "rosbag2-mcap": lambda eps, robot, d, ticks: (d / "bag", write_bag(eps, robot, d / "bag", storage="mcap", ticks=ticks)),
    "rosbag1": lambda eps, robot, d, ticks: (d / "log.bag", write_bag(eps, robot, d / "log.bag", storage="ros1", ticks=ticks)),
    "lerobot": lambda eps, robot, d, ticks: (d / "lerobot", write_lerobot(eps, robot, d / "lerobot", episodes_per_file=1)),
    "csv-wide": lambda eps, robot, d, ticks: (d / "log.csv", write_csv(eps, robot, d / "log.csv", ticks=ticks)),
    "csv-files": lambda eps, robot, d, ticks: (d / "csv", write_csv(eps, robot, d / "csv", wide=False, ticks=ticks)),
}


def assert_same_episodes(original, imported, rtol, measurements=True):
    assert len(imported) == len(original)
    for a, b in zip(original, imported):
        assert b.num_steps == a.num_steps
        for k, v in a.observations.items():
            np.testing.assert_allclose(b.observations[k], v, rtol=rtol, atol=rtol, err_msg=k)
        for k in ("actions", "rewards", "terminations", "truncations"):
            np.testing.assert_allclose(getattr(b, k), getattr(a, k), rtol=rtol, atol=rtol, err_msg=k)
        if a.step_times is not None:
            np.testing.assert_allclose(b.step_times, a.step_times, atol=1e-6)
        if measurements:
            for k, (times, values) in a.measurements.items():
                np.testing.assert_allclose(b.measurements[k][0], times, atol=1e-9, err_msg=k)
                np.testing.assert_array_equal(b.measurements[k][1], values, err_msg=k)


@pytest.mark.parametrize("fmt", WRITERS)
@pytest.mark.parametrize("which", ["panda", "drone"])
def test_round_trip_gives_the_recorded_arrays(fmt, which, request, tmp_path):
    robot, eps = request.getfixturevalue(which)
    source, mapping = WRITERS[fmt](eps, robot, tmp_path, 8 if which == "drone" else 1)
    result = import_log(source, robot, mapping)
    # LeRobot stores float32 values and timestamps and per-step stacks, not native-rate streams
    assert_same_episodes(eps, result.episodes, rtol=1e-6 if fmt == "lerobot" else 1e-12, measurements=fmt != "lerobot")
    assert result.problems.dropped_samples == 0
    if which == "panda":  # the log's per-step streams become measurements the slot rule restacks
        assert all(len(ep.measurements["joint_angles"][0]) == ep.num_steps + 1 for ep in result.episodes)


@pytest.mark.parametrize("cut", [EpisodeCut(by="gap", gap=0.5), EpisodeCut(by="marker", topic="episode")])
def test_episodes_cut_at_pauses_in_the_commands_or_at_markers(cut, panda, tmp_path):
    robot, eps = panda
    mapping = write_csv(eps, robot, tmp_path / "csv", wide=False)
    got = import_log(tmp_path / "csv", robot, mapping.model_copy(update={"episodes": cut})).episodes
    assert_same_episodes(eps, got, rtol=1e-12, measurements=False)


def test_episodes_of_fixed_length_tile_one_long_log(panda, tmp_path):
    robot, (ep, _) = panda
    mapping = write_csv([ep], robot, tmp_path / "csv", wide=False)
    mapping = mapping.model_copy(update={"episodes": EpisodeCut(by="length", length=4), "truncations": None})
    got = import_log(tmp_path / "csv", robot, mapping).episodes
    assert [e.num_steps for e in got] == [4, 2]
    np.testing.assert_array_equal(np.concatenate([e.actions for e in got]), ep.actions)
    np.testing.assert_array_equal(got[1].observations["joint_angles"], ep.observations["joint_angles"][4:])
    assert [e.truncations[-1] for e in got] == [True, True]  # no truncation field: each cut is a truncation


def _write_rows(path, header, rows):
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(header)
        w.writerows(rows)


CART = RobotConfig(
    name="cart", control_period=0.1, actions=[ActionDim(name="u", unit="m/s", low=-10, high=10)],
    streams=[SensorStream(name="state", dim=2, period=0.1, unit="m", ranges=[(-1, 1)] * 2),
             SensorStream(name="tilt", dim=1, period=0.05, unit="rad", ranges=[(-1, 1)])],
)


def _cart_log(tmp_path, command_times, obs_times=None):
    """A directory of CSV files for the CART robot: one per stream ('state', 'tilt' twice as
    fast) and 'cmd', command i holding the value i + 1."""
    dt = CART.control_period
    obs_times = np.arange(0, 6) * dt if obs_times is None else np.asarray(obs_times)
    d = tmp_path / "log"
    d.mkdir(exist_ok=True)
    for s in CART.streams:
        times = obs_times if s.period == dt else np.sort(np.concatenate([obs_times, obs_times[:-1] + s.period]))
        _write_rows(d / f"{s.name}.csv", ["time", *(f"v[{j}]" for j in range(s.dim))],
                    [[repr(float(t)), *(repr(float(i + j)) for j in range(s.dim))] for i, t in enumerate(times)])
    _write_rows(d / "cmd.csv", ["time", "u"], [[repr(float(t)), float(i + 1)] for i, t in enumerate(command_times)])
    mapping = ImportMapping(streams={s.name: {"topic": s.name, "fields": ["v"]} for s in CART.streams},
                            actions={"topic": "cmd", "fields": ["u"]})
    return d, mapping


def test_commands_are_held_to_the_control_period(tmp_path):
    dt = CART.control_period
    # step 1 has no command (held from step 0), step 2's arrives late but within its first
    # half, step 4 has two (the later one counts)
    d, mapping = _cart_log(tmp_path, [0.0, 2.4 * dt, 3 * dt, 4 * dt, 4.3 * dt])
    (ep,) = import_log(d, CART, mapping).episodes
    assert ep.num_steps == 5
    np.testing.assert_array_equal(ep.actions[:, 0], [1, 1, 2, 3, 5])
    np.testing.assert_allclose(ep.step_times, np.arange(6) * dt)
    # tilt (50 ms) stacks two per step by the slot rule: step 2 at 0.2 s holds those of 0.15 and 0.2 s
    times, values = ep.measurements["tilt"]
    np.testing.assert_array_equal(ep.observations["tilt"][2, :, 0], values[[3, 4], 0])


def test_nan_names_topic_field_and_time_or_is_dropped(tmp_path):
    dt = CART.control_period
    d, mapping = _cart_log(tmp_path, list(np.arange(5) * dt))
    rows = list(csv.reader(open(d / "state.csv")))
    rows[3][2] = "nan"
    _write_rows(d / "state.csv", rows[0], rows[1:])
    with pytest.raises(DatasetError, match=rf"table 'state', field v\[1\]: nan at {2 * dt:.6f} s"):
        import_log(d, CART, mapping)
    result = import_log(d, CART, mapping, drop=True)
    assert result.problems.samples == {"NaN or infinite": 1}
    (ep,) = result.episodes
    assert len(ep.measurements["state"][0]) == 5 and np.isfinite(ep.observations["state"]).all()


def test_time_going_back_is_named_or_dropped(tmp_path):
    dt = CART.control_period
    d, mapping = _cart_log(tmp_path, list(np.arange(5) * dt), obs_times=np.array([0, 1, 2, 1.5, 3, 4, 5]) * dt)
    with pytest.raises(DatasetError, match=rf"time goes back to {1.5 * dt:.6f} s after {2 * dt:.6f} s"):
        import_log(d, CART, mapping)
    assert import_log(d, CART, mapping, drop=True).problems.samples["time going back"] == 1


def test_a_gap_stops_the_import_or_drops_the_episode(tmp_path):
    dt = CART.control_period
    obs = np.concatenate([np.arange(0, 3), np.arange(10, 14)]) * dt
    d, mapping = _cart_log(tmp_path, list(np.arange(13) * dt), obs_times=obs)
    with pytest.raises(DatasetError, match=rf"table 'state', field v: nothing for {8 * dt:.3f} s after {2 * dt:.6f} s \(max_gap"):
        import_log(d, CART, mapping)
    with pytest.raises(DatasetError, match="no episode with a complete step after dropping"):
        import_log(d, CART, mapping, drop=True)
    assert import_log(d, CART, mapping.model_copy(update={"max_gap_periods": 20.0})).episodes[0].num_steps == 13


def _with_stream(mapping, name, **update):
    return mapping.model_copy(update={"streams": {**mapping.streams, name: mapping.streams[name].model_copy(update=update)}})


def test_missing_topic_field_and_shape_mismatch(tmp_path):
    d, mapping = _cart_log(tmp_path, [0.0, 0.1, 0.2])
    with pytest.raises(DatasetError, match=r"no table 'imu' \(it has 'cmd', 'state', 'tilt'\)"):
        import_log(d, CART, _with_stream(mapping, "state", topic="imu"))
    with pytest.raises(DatasetError, match=r"table 'state': no column 'w' \(it has v\[0\], v\[1\]\)"):
        import_log(d, CART, _with_stream(mapping, "state", fields=["w"]))
    with pytest.raises(ConfigError, match=r"field v\[0:1\]: 1 values per message, but stream 'state' has 2"):
        import_log(d, CART, _with_stream(mapping, "state", fields=["v[0:1]"]))


def test_units_convert_or_are_refused(tmp_path):
    robot = default_robot_config("drone-sim")
    mapping = ImportMapping(streams={s.name: {"fields": ["x"]} for s in robot.streams}, actions={"fields": ["u"], "ticks": 8})
    deg = mapping.model_copy(update={"streams": {**mapping.streams, "compass": mapping.streams["compass"].model_copy(update={"unit": "deg"})}})
    assert deg.factor(deg.streams["compass"], "rad", "x") == pytest.approx(np.pi / 180)
    bad = mapping.model_copy(update={"streams": {**mapping.streams, "compass": mapping.streams["compass"].model_copy(update={"unit": "grad"})}})
    with pytest.raises(ConfigError, match="import.streams.compass: the log's unit 'grad' is not the robot config's 'rad'; give a scale"):
        bad.check_against(robot)
    with pytest.raises(ConfigError, match="no source for robot stream"):
        mapping.model_copy(update={"streams": {}}).check_against(robot)
    with pytest.raises(ConfigError, match="ticks: 5 does not divide the 24"):
        mapping.model_copy(update={"actions": mapping.actions.model_copy(update={"ticks": 5})}).check_against(robot)


def test_bag_header_stamps_and_whole_messages(tmp_path):
    """A Vector3Stamped stream read by its header stamp, ``vector`` giving its x, y, z;
    stamps that go back are named; a field the message lacks is named with those it has."""
    from rosbags.rosbag2 import Writer
    from rosbags.typesys import Stores, get_typestore

    robot = RobotConfig(name="gyro", control_period=0.1, actions=[ActionDim(name="u", low=-10, high=10)],
                        streams=[SensorStream(name="rate", dim=3, period=0.1, ranges=[(-1, 1)] * 3)])
    ts = get_typestore(Stores.ROS2_HUMBLE)
    V, H, T, Time = (ts.types[k] for k in ("geometry_msgs/msg/Vector3Stamped", "std_msgs/msg/Header",
                                           "geometry_msgs/msg/Vector3", "builtin_interfaces/msg/Time"))
    F, L = ts.types["std_msgs/msg/Float64MultiArray"], ts.types["std_msgs/msg/MultiArrayLayout"]
    stamps = [100 + k * 0.1 for k in range(6)]
    stamps[3], stamps[4] = stamps[4], stamps[3]
    with Writer(tmp_path / "bag", version=9) as w:
        rate = w.add_connection("/rate", V.__msgtype__, typestore=ts)
        cmd = w.add_connection("/cmd", F.__msgtype__, typestore=ts)
        for k, st in enumerate(stamps):  # logged 1 ms apart, stamped 0.1 s apart
            ns = int(round(st * 1e9))
            msg = V(header=H(stamp=Time(sec=ns // 10**9, nanosec=ns % 10**9), frame_id=""), vector=T(x=k, y=2.0 * k, z=-1.0))
            w.write(rate, 5 * 10**9 + k * 10**6, ts.serialize_cdr(msg, V.__msgtype__))
            w.write(cmd, 5 * 10**9 + k * 10**6, ts.serialize_cdr(F(layout=L(dim=[], data_offset=0), data=np.array([float(k)])), F.__msgtype__))
    mapping = ImportMapping(streams={"rate": {"topic": "/rate", "fields": ["vector"], "stamp": "header"}},
                            actions={"topic": "/cmd", "fields": ["data"], "stamp": "header"}, steps="actions")
    # header stamps on the bag's clock: seconds since its first logged message (5 s)
    with pytest.raises(DatasetError, match=r"topic /rate, field vector: time goes back to 95.300000 s after 95.400000 s"):
        import_log(tmp_path / "bag", robot, mapping)
    with pytest.raises(DatasetError, match=r"bag: topic /cmd: std_msgs/msg/Float64MultiArray has no header.stamp$"):
        import_log(tmp_path / "bag", robot, mapping, drop=True)
    mapping = mapping.model_copy(update={"actions": mapping.actions.model_copy(update={"stamp": "log"})})
    with pytest.raises(DatasetError, match=r"a step every 0.001000 s, but the robot config's control period is 0.1 s"):
        import_log(tmp_path / "bag", robot, mapping, drop=True)
    with pytest.raises(DatasetError, match=r"topic /rate: geometry_msgs/msg/Vector3Stamped has no field 'vector.w' \(at 'w'; there: x, y, z\)"):
        import_log(tmp_path / "bag", robot, _with_stream(mapping, "rate", fields=["vector.w"]))
    with pytest.raises(DatasetError, match="the episode from 0.000000 s has no complete step"):
        import_log(tmp_path / "bag", robot, _with_stream(mapping, "rate", stamp="log").model_copy(update={"steps": "grid"}))


def test_nan_in_a_bag_is_named_with_its_field_index(drone, tmp_path):
    robot, eps = drone
    times, values = eps[0].measurements["mocap_pose"]
    values = values.copy()
    values[5, 2] = np.nan
    bad = dataclasses.replace(eps[0], measurements={**eps[0].measurements, "mocap_pose": (times, values)})
    mapping = write_bag([bad], robot, tmp_path / "bag", storage="mcap", ticks=8)
    with pytest.raises(DatasetError, match=rf"topic /lssm/mocap_pose, field data\[2\]: nan at {times[5]:.6f} s"):
        import_log(tmp_path / "bag", robot, mapping)
    (ep,) = import_log(tmp_path / "bag", robot, mapping, drop=True).episodes
    assert len(ep.measurements["mocap_pose"][0]) == len(times) - 1


def test_a_single_storage_file_of_a_rosbag2_reads_as_its_directory(panda, tmp_path):
    robot, eps = panda
    mapping = write_bag(eps, robot, tmp_path / "bag", storage="mcap")
    (file,) = (tmp_path / "bag").glob("*.mcap")
    assert_same_episodes(eps, import_log(file, robot, mapping).episodes, rtol=1e-12)


def test_header_stamps_are_for_bags_only(tmp_path):
    d, mapping = _cart_log(tmp_path, [0.0, 0.1])
    with pytest.raises(ConfigError, match="stamp: header is for bags"):
        import_log(d, CART, _with_stream(mapping, "state", stamp="header"))


def test_a_message_with_the_wrong_number_of_values_is_named_or_dropped(tmp_path):
    from rosbags.rosbag2 import Writer
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.ROS2_HUMBLE)
    F, L = ts.types["std_msgs/msg/Float64MultiArray"], ts.types["std_msgs/msg/MultiArrayLayout"]
    topics = {"/state": 2, "/tilt": 1, "/cmd": 1}
    with Writer(tmp_path / "bag", version=9) as w:
        conns = {t: w.add_connection(t, F.__msgtype__, typestore=ts) for t in topics}
        for k in range(11):  # tilt every 50 ms, the rest every 100 ms
            for t, dim in topics.items():
                if t != "/tilt" and k % 2:
                    continue
                n = 1 if (t == "/state" and k == 4) else dim  # one short state message at 0.2 s
                msg = F(layout=L(dim=[], data_offset=0), data=np.full(n, float(k)))
                w.write(conns[t], 10**9 + k * 50_000_000, ts.serialize_cdr(msg, F.__msgtype__))
    mapping = ImportMapping(streams={s.name: {"topic": f"/{s.name}", "fields": ["data"]} for s in CART.streams},
                            actions={"topic": "/cmd", "fields": ["data"]})
    with pytest.raises(DatasetError, match=r"bag: topic /state, field data: 1 values at 0.200000 s, expected 2$"):
        import_log(tmp_path / "bag", CART, mapping)
    result = import_log(tmp_path / "bag", CART, mapping, drop=True)
    assert result.problems.samples == {"wrong number of values": 1}
    (ep,) = result.episodes
    assert ep.num_steps == 5 and len(ep.measurements["state"][0]) == 5
    np.testing.assert_array_equal(ep.observations["state"][2], [2.0, 2.0])  # the one of 0.1 s held


def test_a_lerobot_dataset_from_elsewhere_with_one_state_column(tmp_path):
    """Two episodes in one parquet file, timestamps restarting, integer fps, a text column,
    the streams slices of one ``observation.state`` column."""
    import json

    import pyarrow as pa
    import pyarrow.parquet as pq

    rows = []
    for e, frames in enumerate((4, 3)):
        for k in range(frames):
            rows.append({"observation.state": [e + k, -k, 0.5 * k], "action": [10.0 * e + k], "timestamp": 0.1 * k,
                         "episode_index": e, "frame_index": k, "index": len(rows), "task": "push"})
    (tmp_path / "ds" / "data" / "chunk-000").mkdir(parents=True)
    (tmp_path / "ds" / "meta").mkdir()
    pq.write_table(pa.Table.from_pylist(rows), tmp_path / "ds" / "data" / "chunk-000" / "file-000.parquet")
    (tmp_path / "ds" / "meta" / "info.json").write_text(json.dumps({"codebase_version": "v3.0", "fps": 10}))
    mapping = ImportMapping(streams={"state": {"fields": ["observation.state[0:2]"]}, "tilt": {"fields": ["observation.state[2]"]}},
                            actions={"fields": ["action"]}, steps="actions", episodes={"by": "column", "topic": "episode_index"})
    a, b = import_log(tmp_path / "ds", CART, mapping).episodes
    assert (a.num_steps, b.num_steps) == (3, 2)
    np.testing.assert_array_equal(b.observations["state"], [[1, 0], [2, -1], [3, -2]])
    np.testing.assert_array_equal(a.actions[:, 0], [0, 1, 2])
    np.testing.assert_array_equal(b.actions[:, 0], [10, 11])
    # tilt, twice as fast as the steps, holds each frame's value in both slots of its step
    np.testing.assert_array_equal(a.observations["tilt"][:, :, 0], [[0, 0], [0, 0.5], [0.5, 1.0], [1.0, 1.5]])
    (tmp_path / "ds" / "meta" / "info.json").write_text(json.dumps({"codebase_version": "v2.1"}))
    with pytest.raises(DatasetError, match="LeRobot codebase_version v2.1; lssm reads v3 datasets"):
        import_log(tmp_path / "ds", CART, mapping)


def test_csv_time_in_milliseconds_and_cells_that_are_not_numbers(tmp_path):
    d, mapping = _cart_log(tmp_path, [0.0, 0.1, 0.2, 0.3])
    for f in d.glob("*.csv"):
        rows = list(csv.reader(open(f)))
        _write_rows(f, rows[0], [[repr(float(r[0]) * 1000), *r[1:]] for r in rows[1:]])
    (ep,) = import_log(d, CART, mapping.model_copy(update={"time_unit": "ms"})).episodes
    assert ep.num_steps == 4
    np.testing.assert_allclose(ep.step_times, [0, 0.1, 0.2, 0.3, 0.4])
    rows = list(csv.reader(open(d / "cmd.csv")))
    rows[2][1] = "fast"
    _write_rows(d / "cmd.csv", rows[0], rows[1:])
    with pytest.raises(DatasetError, match=r"cmd.csv: row 3, column 'u': 'fast' is not a number"):
        import_log(d, CART, mapping)
