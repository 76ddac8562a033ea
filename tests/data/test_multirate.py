"""Multi-rate streams: stacking measurements at their own rates into model steps."""

import numpy as np
import pytest

from lssm_cli.config.normalise import Normaliser
from lssm_cli.config.robot import RobotConfig
from lssm_cli.data.multirate import StreamBuffer, assemble, per_step, stack
from lssm_cli.errors import DatasetError

STEP = 0.072


def robot() -> RobotConfig:
    """Streams at 9 ms (dim 3), 24 ms (dim 2), 72 ms (dim 4) and 400 ms (dim 1)."""
    def stream(name, dim, period, goal=False):
        return {"name": name, "dim": dim, "period": period, "ranges": [[-1e4, 1e4]] * dim, "goal": goal}

    return RobotConfig.model_validate({
        "name": "multi", "control_period": STEP,
        "actions": [{"name": "a", "low": -1, "high": 1}],
        "streams": [stream("imu", 3, 0.009), stream("mid", 2, 0.024), stream("lidar", 4, 0.072),
                    stream("battery", 1, 0.4), stream("goal", 2, 0.072, goal=True)],
    })


def regular(period, dim, until, offset=0.0):
    """Measurements every ``period`` from ``offset``; value = [arrival index, dim index]."""
    times = np.arange(offset, until + 1e-9, period)
    values = np.stack([np.arange(len(times)) * 10.0 + j for j in range(dim)], 1)
    return times, values


def test_effective_dimensions_as_table_3_2():
    r = robot()
    assert [r.per_step(s) for s in r.streams] == [8, 3, 1, 1, 1]
    assert [r.step_feature_dim(s) for s in r.streams] == [24, 6, 4, 1, 2]
    assert [r.obs_shape(s) for s in r.streams] == [(8, 3), (3, 2), (4,), (1,), (2,)]
    assert per_step(0.072, 0.009) == 8 and per_step(0.072, 0.4) == 1 and per_step(0.1, 0.1) == 1


def test_regular_streams_stack_the_measurements_of_each_step_oldest_first():
    step_times = np.arange(0, 10) * STEP
    times, values = regular(0.009, 3, 1.0)
    out = stack(times, values, step_times, 8, 0.009)
    assert out.shape == (10, 8, 3)
    # step k ends at measurement 8k: it holds measurements 8k-7 .. 8k in order
    for k in range(1, 10):
        np.testing.assert_array_equal(out[k, :, 0], np.arange(8 * k - 7, 8 * k + 1) * 10.0)
    np.testing.assert_array_equal(out[k, 3], [10.0 * (8 * k - 4), 10.0 * (8 * k - 4) + 1, 10.0 * (8 * k - 4) + 2])
    # before the first arrivals the first measurement is back-filled
    np.testing.assert_array_equal(out[0, :, 0], np.zeros(8))


def test_missing_measurements_hold_the_one_before_and_late_ones_fill_a_later_slot():
    times, values = regular(0.009, 1, 0.2)
    keep = np.ones(len(times), bool)
    keep[10] = False  # dropped
    times, values = times[keep], values[keep]
    late = times.copy()
    late[13] += 0.006  # measurement 14 arrives 6 ms late (more than half a period)
    out = stack(late, values, np.array([2 * STEP]), 8, 0.009)[0, :, 0] / 10.0
    # step at 144 ms: slots stand for measurements 9..16
    np.testing.assert_array_equal(out, [9, 9, 11, 12, 13, 13, 15, 16])


def test_jitter_within_half_a_period_changes_nothing():
    times, values = regular(0.009, 2, 0.5)
    rng = np.random.default_rng(0)
    jittered = np.sort(times + rng.uniform(-0.004, 0.004, len(times)))
    jittered[0] = 0.0
    step_times = np.arange(1, 6) * STEP
    exact = stack(times, values, step_times, 8, 0.009)
    np.testing.assert_array_equal(stack(np.minimum(jittered, times), values, step_times, 8, 0.009), exact)


def test_a_step_never_uses_a_measurement_that_arrived_after_it():
    times, values = regular(0.009, 1, 0.3, offset=0.004)  # arrivals between step boundaries
    step_times = np.arange(1, 4) * STEP
    out = stack(times, values, step_times, 8, 0.009)[..., 0] / 10.0
    for k, t in enumerate(step_times):
        assert (times[out[k].astype(int)] <= t + 1e-12).all()
        assert times[int(out[k, -1])] > t - 0.009  # and the last slot is the freshest


def test_slow_streams_hold_their_latest_value():
    times, values = regular(0.4, 1, 2.0)
    out = stack(times, values, np.arange(0, 20) * STEP, 1, 0.4)[:, 0, 0] / 10.0
    np.testing.assert_array_equal(out, np.floor(np.arange(0, 20) * STEP / 0.4 + 1e-9))


def test_assemble_and_flatten_give_the_stated_model_inputs_in_order():
    r = robot()
    until = 1.0
    meas = {"imu": regular(0.009, 3, until), "mid": regular(0.024, 2, until), "lidar": regular(0.072, 4, until),
            "battery": regular(0.4, 1, until), "goal": regular(0.072, 2, until)}
    step_times = np.arange(0, 12) * STEP
    obs = assemble(r, meas, step_times)
    assert {k: v.shape for k, v in obs.items()} == {"imu": (12, 8, 3), "mid": (12, 3, 2), "lidar": (12, 4),
                                                  "battery": (12, 1), "goal": (12, 2)}
    x = Normaliser(r).flatten(obs, goal=False)
    assert x.shape == (12, 24 + 6 + 4 + 1)
    # the imu block is 8 measurements x 3 dims, oldest first, normalised by the range
    np.testing.assert_allclose(x[5, :24] * 1e4, obs["imu"][5].reshape(-1))
    np.testing.assert_allclose(x[5, 24:30] * 1e4, obs["mid"][5].reshape(-1))
    assert Normaliser(r).flatten(obs, goal=True).shape == (12, 2)


def test_bad_measurements_are_refused_with_the_stream_named():
    r = robot()
    times, values = regular(0.009, 3, 0.2)
    with pytest.raises(DatasetError, match="imu.*arrival order"):
        stack(times[::-1], values, np.array([0.1]), 8, 0.009, "imu")
    with pytest.raises(DatasetError, match="no measurements of stream 'mid'"):
        assemble(r, {"imu": (times, values)}, np.array([0.1]))
    with pytest.raises(DatasetError, match="imu.*expected \\(N, 3\\)"):
        assemble(r, {"imu": (times, values[:, :2])}, np.array([0.1]), streams=["imu"])


def test_stream_buffer_matches_the_offline_stack():
    times, values = regular(0.009, 3, 0.5, offset=0.002)
    buf = StreamBuffer(3)
    for t, v in zip(times, values):
        buf.add(t, v)
    for t in (0.0, 0.072, 0.3):
        np.testing.assert_array_equal(buf.at(t, 8, 0.009), stack(times, values, np.array([t]), 8, 0.009)[0])
    t_new, v_new = buf.since(0.3)
    assert (t_new > 0.3).all() and len(t_new) == (times > 0.3).sum() and v_new.shape == (len(t_new), 3)
    with pytest.raises(ValueError):
        buf.add(0.1, np.zeros(3))


def multirate_episode(r, steps, seed=0):
    """An episode of ``r`` with native-rate measurements (jittered, one dropped) and the
    per-step stacks a recorder would store beside them."""
    from lssm_cli.data import Episode

    rng = np.random.default_rng(seed)
    until = steps * STEP
    meas = {}
    for s in r.streams:
        times = np.arange(0, until + 1e-9, s.period)
        times = np.sort(np.maximum(times + rng.uniform(-0.3, 0.3, len(times)) * s.period, 0.0))
        meas[s.name] = (times, rng.uniform(-50, 50, (len(times), s.dim)))
    step_times = np.arange(steps + 1) * STEP
    return Episode(observations=assemble(r, meas, step_times), actions=rng.uniform(-1, 1, (steps, 1)).astype(np.float32),
                   rewards=-rng.random(steps), terminations=np.zeros(steps, bool), truncations=np.eye(1, steps, steps - 1, dtype=bool)[0],
                   measurements=meas, step_times=step_times)


def test_the_store_keeps_native_rate_measurements_and_stacked_observations(tmp_path):
    from lssm_cli.data import DatasetWriter, load_episodes

    r = robot()
    ep = multirate_episode(r, 7)
    with DatasetWriter(tmp_path / "d.h5", robot_config=r, env_id="none", policy="random") as w:
        w.add(ep)
    (back,) = load_episodes(tmp_path / "d.h5")
    assert back.observations["imu"].shape == (8, 8, 3)
    for k in ep.measurements:
        np.testing.assert_array_equal(back.measurements[k][0], ep.measurements[k][0])
        np.testing.assert_array_equal(back.measurements[k][1], ep.measurements[k][1])
        np.testing.assert_array_equal(back.observations[k], ep.observations[k])
    np.testing.assert_array_equal(back.step_times, ep.step_times)
    bad = multirate_episode(r, 7)
    bad.observations["imu"] = bad.observations["imu"][:, -1]  # one measurement per step: wrong for 9 ms
    with DatasetWriter(tmp_path / "e.h5", robot_config=r, env_id="none", policy="random") as w:
        with pytest.raises(DatasetError, match="imu.*expected \\(8, 8, 3\\)"):
            w.add(bad)


def test_sequences_stack_from_measurements_and_read_through_a_subset_config(tmp_path):
    from lssm_cli.data import DatasetWriter
    from lssm_cli.data.sequences import Sequences

    r = robot()
    with DatasetWriter(tmp_path / "d.h5", robot_config=r, env_id="none", policy="random") as w:
        for i in range(3):
            w.add(multirate_episode(r, 6, seed=i))
    full = Sequences.from_datasets([tmp_path / "d.h5"])
    assert full.obs_dim == 35 and full.x[0].shape == (7, 35) and full.goal_dim == 2
    # a config that reads only the lidar and a 24 ms copy of the imu stream at another rate
    sub = r.model_copy(update={"streams": [r.stream("lidar"), r.stream("imu").model_copy(update={"period": 0.024}), r.stream("goal")]})
    part = Sequences.from_datasets([tmp_path / "d.h5"], robot=sub)
    assert part.obs_dim == 4 + 3 * 3
    np.testing.assert_array_equal(part.x[1][:, :4], full.x[1][:, 24 + 6 : 24 + 6 + 4])
    times, values = multirate_episode(r, 6, seed=1).measurements["imu"]
    expect = Normaliser(sub).normalise("imu", stack(times, values, np.arange(7) * STEP, 3, 0.024))
    np.testing.assert_allclose(part.x[1][:, 4:], expect.reshape(7, 9).astype(np.float32), rtol=1e-6)
    missing = r.model_copy(update={"streams": [r.stream("lidar").model_copy(update={"name": "sonar"})]})
    with pytest.raises(DatasetError, match="sonar"):
        Sequences.from_datasets([tmp_path / "d.h5"], robot=missing)
