"""Simulated drone (thesis 3.4, 3.5, Table 3.2) and its PID exploration policy (3.5.1)."""

from __future__ import annotations

import json
import math
import time
import warnings

import gymnasium
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import lssm_cli  # noqa: F401  (registers lssm/DroneSim-v0)
from lssm_cli.config import builtin_robot_config
from lssm_cli.control.pid import PIDExplorer
from lssm_cli.control.runtime import make_collection_policy
from lssm_cli.envs import ENV_ALIASES, default_robot_config, make_env
from lssm_cli.envs import drone as D
from lssm_cli.errors import ConfigError, UsageError

HOVER = {"start": [0.0, 0.0, 0.0], "start_height": 0.8}


def _hold(env, command, steps):
    """Hold one tick command (normalised) for ``steps`` steps; the last step's outputs."""
    action = np.tile(np.asarray(command, dtype=np.float32), D.TICKS_PER_STEP)
    for _ in range(steps):
        out = env.step(action)
    return out


def _steps(seconds):
    return int(round(seconds / D.STEP))


# ---------------------------------------------------------------- low-level controller


@pytest.mark.parametrize("axis", [1, 2], ids=["roll", "pitch"])
def test_attitude_step_is_tracked(axis):
    env = D.DroneSimEnv()
    env.reset(seed=0, options=HOVER)
    command = [0.0, 0.0, 0.0]
    command[axis] = 0.2 / D.ROLL_LIMIT
    _hold(env, command, _steps(0.5))
    rpy = env.state["rpy"]
    assert rpy[axis - 1] == pytest.approx(0.2, abs=0.01)
    assert abs(rpy[2 - axis]) < 0.005  # the other axis stays level


def test_yaw_rate_command_gives_the_rate():
    env = D.DroneSimEnv(yaw=True)
    env.reset(seed=0, options=HOVER)
    _hold(env, [0.0, 0.0, 0.0, 1.0 / D.YAW_RATE_LIMIT], _steps(0.5))
    yaw0 = env.state["rpy"][2]
    _hold(env, [0.0, 0.0, 0.0, 1.0 / D.YAW_RATE_LIMIT], _steps(1.0))
    turned = D.wrap_angle(env.state["rpy"][2] - yaw0)
    assert turned / (_steps(1.0) * D.STEP) == pytest.approx(1.0, rel=0.05)


def test_yaw_is_held_when_disabled():
    env = D.DroneSimEnv()
    env.reset(seed=0, options={**HOVER, "start": [0.0, 0.0, math.pi / 2]})
    _hold(env, [0.0, 0.5, 0.5], _steps(1.0))
    assert env.state["rpy"][2] == pytest.approx(math.pi / 2, abs=0.03)  # tilt geometry only


def test_levels_itself_after_a_disturbance():
    env = D.DroneSimEnv()
    env.reset(seed=0, options={**HOVER, "start_tilt": [0.3, -0.2]})
    _hold(env, [0.0, 0.0, 0.0], _steps(1.0))
    assert np.all(np.abs(env.state["rpy"][:2]) < 0.01)


def test_commands_are_averaged_over_6_ticks():
    history = np.zeros((D.MOVING_AVERAGE - 1, 3))
    step = np.tile([1.0, 0.0, -1.0], (8, 1))
    smooth, history = D.moving_average(history, step)
    np.testing.assert_allclose(smooth[:, 0], [1 / 6, 2 / 6, 3 / 6, 4 / 6, 5 / 6, 1, 1, 1])
    np.testing.assert_allclose(smooth[:, 2], -smooth[:, 0])
    smooth, _ = D.moving_average(history, np.zeros((8, 3)))  # the history carries over steps
    np.testing.assert_allclose(smooth[:, 0], [5 / 6, 4 / 6, 3 / 6, 2 / 6, 1 / 6, 0, 0, 0], atol=1e-12)


def test_zero_commands_hover():
    """Throttle 0 hovers at a full battery: drift below 0.1 m in 3 s."""
    env = D.DroneSimEnv()
    env.reset(seed=0, options=HOVER)
    _hold(env, [0.0, 0.0, 0.0], _steps(3.0))
    assert np.linalg.norm(env.state["position"] - [0.0, 0.0, 0.8]) < 0.1


def _altitude_hold(env, seconds, charge=1.0):
    """Throttles of a PI altitude hold at 0.8 m over ``seconds`` of flight."""
    env.reset(seed=0, options={**HOVER, "charge": charge})
    integral, throttles = 0.0, []
    for _ in range(_steps(seconds)):
        s = env.state
        error = 0.8 - s["position"][2]
        integral += error * D.STEP
        throttle = float(np.clip(0.6 * error - 0.4 * s["velocity"][2] + 0.5 * integral, -1.0, 1.0))
        throttles.append(throttle)
        env.step(np.tile(np.float32([throttle, 0.0, 0.0]), D.TICKS_PER_STEP))
    return np.array(throttles)


def test_battery_sag_raises_the_hover_throttle():
    env = D.DroneSimEnv()
    obs, _ = env.reset(seed=0, options=HOVER)
    throttles = _altitude_hold(env, 30.0)
    early, late = throttles[_steps(5):_steps(8)].mean(), throttles[-_steps(3):].mean()
    assert late > early + 0.01
    assert abs(early) < 0.03  # throttle 0 roughly hovers on a full battery
    obs, *_ = env.step(np.zeros(24, np.float32))
    assert obs["battery"][0] < 16.3  # sagged from about 16.3 V at hover
    low = _altitude_hold(env, 8.0, charge=0.2)[-_steps(3):].mean()
    assert low > late + 0.1


def test_rests_on_the_floor_and_survives_walls():
    env = D.DroneSimEnv()
    env.reset(seed=0, options={"start": [0.0, 0.0, 0.0]})
    _, _, terminated, _, info = _hold(env, [-1.0, 0.5, 0.5], _steps(1.0))
    assert info["on_floor"] and not terminated
    np.testing.assert_allclose(env.state["position"], [0.0, 0.0, D.Z_FLOOR])
    assert np.all(env.state["velocity"] == 0.0)

    env.reset(seed=0, options=HOVER)
    collided = False
    for _ in range(_steps(2.0)):
        _, _, terminated, _, info = _hold(env, [0.1, 0.0, 1.0], 1)
        collided |= info["collision"]
        assert not terminated
    assert collided and env.state["position"][0] == pytest.approx(D.X_MAX)
    _hold(env, [0.0, 0.0, -0.5], _steps(1.5))  # flies off the wall
    assert env.state["position"][0] < D.X_MAX - 0.2 and env.state["position"][2] > 0.3


def test_throttle_limit_keeps_it_below_1_2_m():
    env = D.DroneSimEnv()
    env.reset(seed=0, options={"start": [0.0, 0.0, 0.0]})
    heights = []
    for _ in range(_steps(4.0)):
        _hold(env, [1.0, 0.0, 0.0], 1)
        heights.append(env.state["position"][2])
    assert max(heights) < D.Z_LIMIT + 0.02
    assert heights[-1] > D.Z_LIMIT - 0.02


# ---------------------------------------------------------------- sensors


def _analytic_horizontal(x, y, yaw):
    """Distances from (x, y) to the 1.5 m cage walls along the 8 horizontal rays."""
    out = []
    for k in range(8):
        a = yaw + k * math.pi / 4
        c, s = math.cos(a), math.sin(a)
        ts = []
        if abs(c) > 1e-9:
            ts.append(((1.5 if c > 0 else -1.5) - x) / c)
        if abs(s) > 1e-9:
            ts.append(((1.5 if s > 0 else -1.5) - y) / s)
        out.append(min(ts))
    return np.array(out)


@pytest.mark.parametrize("yaw", [0.0, math.pi / 2, 0.3])
def test_rangefinders_read_the_wall_distances(yaw):
    env = D.DroneSimEnv(yaw=True)
    obs, _ = env.reset(seed=1, options={"start": [0.5, -0.3, yaw], "start_height": 0.8})
    true = np.clip(_analytic_horizontal(0.5, -0.3, yaw), *D.LIDAR_RANGE)
    sigma = D.LIDAR_STD + D.LIDAR_REL_STD * true
    assert np.all(np.abs(obs["lidar"][:8] - true) < 4 * sigma)
    # the down-tilted rays see the floor 0.8 m below (where no wall is nearer)
    down = min(0.8 / math.sin(math.pi / 4), 3.5)
    floor_rays = _analytic_horizontal(0.5, -0.3, yaw) / math.cos(math.pi / 4) > down
    assert np.all(np.abs(obs["lidar"][16:][floor_rays] - down) < 4 * (D.LIDAR_STD + D.LIDAR_REL_STD * down))


def test_stack_shapes_and_measurements():
    env = D.DroneSimEnv()
    obs, info = env.reset(seed=3)
    shapes = {
        "lidar": (24,), "imu_orientation": (8, 3), "imu_acceleration": (8, 3), "battery": (1,),
        "compass": (8, 1), "mocap_pose": (8, 7), "mocap_velocity": (8, 3), "goal_pose": (7,),
    }
    assert {k: v.shape for k, v in obs.items()} == shapes
    assert env.observation_space.contains(obs)
    assert all(np.array_equal(t, [0.0]) for t, _ in info["measurements"].values())
    np.testing.assert_allclose(obs["imu_acceleration"][-1], [0.0, 0.0, D.G], atol=0.5)  # resting

    times = {name: [] for name in shapes}
    t_prev = 0.0
    for step in range(1, 15):
        obs, _, _, _, info = env.step(env.action_space.sample())
        t = info["time"]
        assert t == pytest.approx(step * D.STEP)
        m = info["measurements"]
        assert len(m["imu_orientation"][0]) == 8 and len(m["mocap_pose"][0]) == 8
        np.testing.assert_allclose(m["imu_orientation"][0], t_prev + D.TICK_MS / 1000 * np.arange(1, 9))
        for name, (ts, values) in m.items():
            assert np.all((ts > t_prev) & (ts <= t)) and values.shape == (len(ts), D.STREAMS[name][0])
            times[name].extend(ts)
        np.testing.assert_array_equal(obs["imu_orientation"][-1], m["imu_orientation"][1][-1])
        np.testing.assert_array_equal(obs["mocap_pose"][0], m["mocap_pose"][1][0])
        assert env.observation_space.contains(obs)
        t_prev = t
    assert all(np.all(np.diff(ts) > 0) for ts in times.values())
    lidar_delay = np.array(times["lidar"]) - D.STEP * np.arange(1, len(times["lidar"]) + 1)
    assert len(times["lidar"]) == 13 and np.all((lidar_delay > 0) & (lidar_delay <= D.LIDAR_LATENCY))
    assert len(times["battery"]) == 2 and np.allclose(times["battery"], [0.405, 0.801])


def test_mocap_velocity_follows_the_motion():
    env = D.DroneSimEnv()
    env.reset(seed=0, options=HOVER)
    obs, *_ = _hold(env, [0.0, 0.0, 0.8], _steps(1.0))
    np.testing.assert_allclose(obs["mocap_velocity"][-1], env.state["velocity"], atol=0.1)
    assert env.state["velocity"][0] > 0.5


# ---------------------------------------------------------------- reward, API


def test_reward_is_eq_3_15():
    env = D.DroneSimEnv(yaw=True)
    env.reset(seed=4, options={**HOVER, "goal": [1.0, -0.5, 1.0, 2.5]})
    action = np.random.default_rng(0).uniform(-1, 1, 32).astype(np.float32)
    _, reward, *_ = env.step(action)
    s = env.state
    d_yaw = (s["rpy"][2] - 2.5 + math.pi) % (2 * math.pi) - math.pi
    expected = (
        -np.sum((s["position"] - [1.0, -0.5, 1.0]) ** 2) - 0.1 * d_yaw**2
        - 0.1 * np.sum(s["velocity"] ** 2) - 0.001 * np.sum(action.astype(np.float64) ** 2)
    )
    assert reward == pytest.approx(expected, rel=1e-9)
    # yaw disabled: no yaw term; vectorised relabelling with other goals
    flat = D.DroneSimEnv()
    goals = np.array([[0.0, 0.0, 0.8, 0.0, 0.0, 0.0, 1.0], [0.0, 0.0, 0.8, 0.0, 0.0, 1.0, 0.0]])
    r = flat.reward_fn(np.array([[0.0, 0.0, 0.8]] * 2), np.zeros((2, 3)), np.zeros(2), np.zeros((2, 24)), goals)
    np.testing.assert_allclose(r, [0.0, 0.0])
    r = env.reward_fn(np.array([[0.0, 0.0, 0.8]] * 2), np.zeros((2, 3)), np.zeros(2), np.zeros((2, 32)), goals)
    np.testing.assert_allclose(r, [0.0, -0.1 * math.pi**2])


def test_check_env_and_registry():
    env = make_env("drone-sim")
    assert ENV_ALIASES["drone-sim"] == "lssm/DroneSim-v0" and isinstance(env, gymnasium.Env)
    assert env.action_space.shape == (24,)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check_env(env.unwrapped)
    assert not caught, [str(w.message) for w in caught]
    assert default_robot_config("drone-sim") == builtin_robot_config("drone-sim")
    yaw_config = D.drone_robot_config(yaw=True)
    assert make_env("drone-sim", robot_config=yaw_config).action_space.shape == (32,)
    assert [a.name for a in yaw_config.actions[:5]] == ["throttle_0", "roll_0", "pitch_0", "yaw_0", "throttle_1"]
    with pytest.raises(ConfigError):
        D.DroneSimEnv(robot_config=yaw_config, yaw=False)
    with pytest.raises(ConfigError):
        D.DroneSimEnv(robot_config=builtin_robot_config("panda-sim"))


def test_episode_and_reset_options():
    env = D.DroneSimEnv(episode_seconds=0.72)
    obs, _ = env.reset(seed=5)
    assert env.state["position"][2] == D.Z_FLOOR and np.all(np.abs(env.state["position"][:2]) <= 1.2)
    quarters = env.state["rpy"][2] / (math.pi / 2)  # axis-aligned start (thesis 3.5.2)
    assert quarters == pytest.approx(round(quarters), abs=1e-9)
    flags = [env.step(np.zeros(24, np.float32))[2:4] for _ in range(10)]
    assert flags[-1] == (False, True) and not any(t or tr for t, tr in flags[:-1])
    obs, _ = env.reset(seed=5, options={"start": [0.2, 0.1, 0.0], "goal": [0.5, 0.5, 1.0, 0.0]})
    np.testing.assert_allclose(obs["goal_pose"], [0.5, 0.5, 1.0, 0.0, 0.0, 0.0, 1.0], atol=0.01)
    for bad in ({"start": [2.0, 0.0, 0.0]}, {"goal": [0.0, 0.0]}, {"start_tilt": [0.1, 0.0]}, {"x": 1}):
        with pytest.raises(UsageError):
            env.reset(options=bad)


# ---------------------------------------------------------------- PID explorer (3.5.1)


def test_pid_explorer_flies_varied_and_stable():
    env = D.DroneSimEnv()
    policy = make_collection_policy("pid", env.robot_config)
    assert isinstance(policy, PIDExplorer) and json.loads(json.dumps(policy.params())) == policy.params()
    obs, _ = env.reset(seed=7)
    policy.reset(np.random.default_rng(7), obs)
    positions, actions = [], []
    start = time.perf_counter()
    truncated = False
    while not truncated:
        action = policy.act(obs)
        actions.append(action)
        obs, _, terminated, truncated, _ = env.step(action)
        positions.append(env.state["position"])
        assert not terminated
    seconds = time.perf_counter() - start
    print(f"\ndrone-sim + pid: {len(actions)} steps in {seconds:.2f} s, {len(actions) / seconds:.0f} steps/s")
    positions, actions = np.array(positions), np.array(actions)
    assert len(actions) == 833 and actions.shape[1] == 24
    assert np.all(np.abs(actions) <= 1.0)
    assert np.mean(positions[_steps(2.0):, 2] > 0.2) > 0.8
    cells = {tuple(c) for c in np.clip(((positions[:, :2] + 1.5) // 1.0).astype(int), 0, 2)}
    assert len(cells) >= 6
    assert np.std(actions[:, 1::3]) > 0.1 and np.std(actions[:, 2::3]) > 0.1


def test_pid_explorer_lands_and_takes_off_again_when_asked():
    """land_prob: some height targets are the floor, so the data show landings, the craft
    sitting on the floor and take-offs (the fly-to-marker protocol starts on the floor)."""
    env = D.DroneSimEnv(episode_seconds=30.0)
    on_floor = {}
    for land in (0.0, 0.3):
        policy = make_collection_policy("pid", env.robot_config, {"land_prob": land, "ceiling_prob": 0})
        obs, _ = env.reset(seed=3)
        policy.reset(np.random.default_rng(3), obs)
        flags, truncated = [], False
        while not truncated:
            obs, _, terminated, truncated, info = env.step(policy.act(obs))
            flags.append(bool(info["on_floor"]))
            assert not terminated
        flags = np.array(flags)
        on_floor[land] = flags.mean()
        take_offs = np.sum(flags[:-1] & ~flags[1:])
        if land:
            assert take_offs >= 2  # landed and lifted off again
    assert on_floor[0.0] < 0.01 and on_floor[0.3] > 0.02
    with pytest.raises(UsageError):
        make_collection_policy("pid", env.robot_config, {"land_prob": 2})


def test_pid_explorer_climbs_into_the_height_limit_when_asked():
    """ceiling_prob: some height targets lie above the throttle limit, so the data show the
    craft held at its height limit (which the learned model must know, or a policy finds
    climbing out of the cage in imagination)."""
    env = D.DroneSimEnv(episode_seconds=30.0)
    high = {}
    for ceiling in (0.0, 0.3):
        policy = make_collection_policy("pid", env.robot_config, {"land_prob": 0, "ceiling_prob": ceiling})
        obs, _ = env.reset(seed=4)
        policy.reset(np.random.default_rng(4), obs)
        z, truncated = [], False
        while not truncated:
            obs, _, _, truncated, _ = env.step(policy.act(obs))
            z.append(env.state["position"][2])
        high[ceiling] = np.mean(np.array(z) > D.Z_LIMIT - 0.05)
        assert max(z) <= D.Z_LIMIT + 0.01
    assert high[0.0] < 0.01 and high[0.3] > 0.05
    with pytest.raises(UsageError):
        make_collection_policy("pid", env.robot_config, {"land_prob": 0.6, "ceiling_prob": 0.6})


def test_pid_explorer_yaw_and_reproducibility():
    env = D.DroneSimEnv(yaw=True, episode_seconds=6.0)
    runs = []
    for _ in range(2):
        policy = make_collection_policy("pid", env.robot_config, {"noise": "0.1"})
        obs, _ = env.reset(seed=8)
        policy.reset(np.random.default_rng(8), obs)
        actions = []
        for _ in range(_steps(6.0)):
            actions.append(policy.act(obs))
            obs, *_ = env.step(actions[-1])
        runs.append(np.array(actions))
    np.testing.assert_array_equal(runs[0], runs[1])
    assert runs[0].shape[1] == 32 and np.std(runs[0][:, 3::4]) > 0.1
    with pytest.raises(UsageError):
        make_collection_policy("pid", env.robot_config, {"gain": 1})
    with pytest.raises(UsageError):
        make_collection_policy("pid", builtin_robot_config("panda-sim"))


def test_step_cost():
    env = D.DroneSimEnv()
    env.reset(seed=0, options=HOVER)
    action = np.zeros(24, np.float32)
    start = time.perf_counter()
    for _ in range(200):
        env.step(action)
    ms = (time.perf_counter() - start) / 200 * 1e3
    print(f"\ndrone-sim: {ms:.2f} ms per 72 ms step")
    assert ms < 20.0  # target is well under 5 ms; loose bound for loaded test machines
