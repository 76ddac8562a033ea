"""drone-sim end to end: PID data with native-rate streams, a model read through the
MocapVel config, an MBAC policy with previous actions (eq. 3.14), relabelled rewards, and
the fly-to-marker protocol."""

import json

import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from lssm_cli.cli.main import app
from lssm_cli.config import load_robot_config
from lssm_cli.data import DatasetWriter, load_episodes
from lssm_cli.data.multirate import assemble
from lssm_cli.envs import make_env
from lssm_cli.run.collect import episode_seeds, run_episode

runner = CliRunner()


@pytest.fixture(scope="module")
def drone_data(tmp_path_factory):
    """Three 6 s PID flights recorded as `lssm collect --env drone-sim --policy pid` does."""
    from lssm_cli.control.runtime import make_collection_policy
    from lssm_cli.envs import default_robot_config

    torch.set_num_threads(1)
    path = tmp_path_factory.mktemp("drone") / "drone.h5"
    robot = default_robot_config("drone-sim")
    env = make_env("drone-sim", episode_seconds=6.0)
    pid = make_collection_policy("pid", robot)
    with DatasetWriter(path, robot_config=robot, env_id="lssm/DroneSim-v0", policy="pid") as w:
        for i in range(3):
            env_seed, rng = episode_seeds(0, i)
            w.add(run_episode(env, pid, env_seed, rng))
    env.close()
    return path


MOCAPVEL = __import__("pathlib").Path(__file__).resolve().parents[2] / "examples" / "robots" / "drone-mocapvel.yaml"


def test_recorded_stacks_equal_the_stacks_rebuilt_from_native_rate_measurements(drone_data):
    (ep, *_) = load_episodes(drone_data)
    robot = load_robot_config(MOCAPVEL)
    assert ep.step_times.shape == (ep.num_steps + 1,) and len(ep.measurements["mocap_pose"][0]) >= 8 * ep.num_steps
    rebuilt = assemble(robot, ep.measurements, ep.step_times)
    for name, v in rebuilt.items():
        np.testing.assert_allclose(v, ep.observations[name], err_msg=name)


def test_relabelled_drone_rewards_follow_eq_3_15_from_the_measurements(drone_data):
    (ep, *_) = load_episodes(drone_data)
    env = make_env("drone-sim")
    r = env.unwrapped.compute_reward({k: v[1:] for k, v in ep.observations.items()}, ep.actions)
    # the env's reward uses the true state, relabelling the (slightly noisy) measurements
    assert np.abs(r - ep.rewards).max() < 0.05 * np.abs(ep.rewards).max() + 0.02
    env.close()


def test_model_policy_and_fly_to_marker_through_the_cli(drone_data, tmp_path):
    model, policy = tmp_path / "m.ckpt", tmp_path / "p.ckpt"
    r = runner.invoke(app, ["fit-model", str(drone_data), "--robot", str(MOCAPVEL), "--out", str(model), "--steps", "6",
                            "-q", "--set", "train.relabel_goals=0.5", "--set", "train.log_every=3"])
    assert r.exit_code == 0, r.output
    r = runner.invoke(app, ["info", str(model), "--json"])
    assert r.exit_code == 0, r.output
    r = runner.invoke(app, ["fit-policy", str(model), "--data", str(drone_data), "--out", str(policy), "--steps", "4", "-q"])
    assert r.exit_code == 0, r.output
    from lssm_cli.models.checkpoint import read_checkpoint

    meta = read_checkpoint(policy).meta
    assert meta.params["prev_actions"] == 2  # eq. 3.14 by the env's default
    assert meta.robot.name == "drone-mocapvel"
    from lssm_cli.control.runtime import load_policy
    from lssm_cli.run.fly_to_marker import PAIRS, evaluate_fly_to_marker

    env = make_env("drone-sim", robot_config=load_robot_config(MOCAPVEL))
    summary, flights = evaluate_fly_to_marker(load_policy(policy), env, pairs=PAIRS[:2], max_s=1.0)
    env.close()
    assert summary["flights"] == 2 and summary["success_rate"] == 0.0  # 1 s cannot hold for 3 s
    assert flights[0]["position_error"].shape == (round(1.0 / 0.072),)
    # collecting with the learned policy records the env's full stream set
    out = tmp_path / "more.h5"
    r = runner.invoke(app, ["collect", "--env", "drone-sim", "--policy", str(policy), "--episodes", "1",
                            "--out", str(out), "-q", "--json"])
    assert r.exit_code == 0, r.output


def test_command_direction_is_where_the_craft_goes():
    from lssm_cli.evaluate.protocols import command_direction

    env = make_env("drone-sim")
    for yaw in (0.0, np.pi / 2, -3 * np.pi / 4):
        for roll, pitch in ((0.0, 0.5), (0.5, 0.0), (-0.4, 0.3)):
            obs, _ = env.reset(seed=0, options={"start": [0.0, 0.0, yaw], "start_height": 0.8})
            start = env.unwrapped.state["position"][:2].copy()
            for _ in range(8):
                env.step(np.tile(np.array([0.0, roll, pitch], np.float32), 8))
            moved = env.unwrapped.state["position"][:2] - start
            want = command_direction(roll, pitch, yaw)
            assert moved @ want / (np.linalg.norm(moved) * np.linalg.norm(want)) > 0.95, (yaw, roll, pitch, moved)
    env.close()


@pytest.mark.slow
def test_policy_quiver_of_an_mbac_policy_through_the_cli(drone_data, tmp_path):
    """Figure 3.5b: mean roll / pitch direction per cage cell over recorded flights."""
    from lssm_cli.control.runtime import load_policy
    from lssm_cli.data.sequences import Sequences
    from lssm_cli.evaluate.protocols import PAIRS, policy_quiver

    model, policy = tmp_path / "m.ckpt", tmp_path / "p.ckpt"
    assert runner.invoke(app, ["fit-model", str(drone_data), "--robot", str(MOCAPVEL), "--out", str(model), "--steps", "3", "-q"]).exit_code == 0
    assert runner.invoke(app, ["fit-policy", str(model), "--data", str(drone_data), "--out", str(policy), "--steps", "2", "-q"]).exit_code == 0
    runtime = load_policy(policy)
    seqs = Sequences.from_datasets([drone_data], robot=runtime.robot_config, keep_raw=True)
    q = policy_quiver(runtime.agent, runtime.robot_config, seqs, min_count=1)
    assert q["counts"].sum() == sum(len(u) for u in seqs.u) and q["centres"].shape == q["directions"].shape
    assert np.all(np.abs(q["centres"]) < 1.5) and np.all(np.isfinite(q["directions"]))
    np.testing.assert_allclose(q["goal"], PAIRS[0][1])
    r = runner.invoke(app, ["evaluate", str(policy), "--env", "drone-sim", "--plots", str(tmp_path / "plots"), "--json"])
    assert r.exit_code == 0, r.output
    assert (tmp_path / "plots" / "policy_quiver.png").stat().st_size > 0  # from the policy's own training data
    r = runner.invoke(app, ["evaluate", str(policy), "--env", "panda-sim", "--protocol", "episodes", "--data", str(drone_data)])
    assert r.exit_code == 2 and "quiver" in r.output


def test_the_goal_seeking_pid_reference_completes_fly_to_marker():
    r = runner.invoke(app, ["evaluate", "pid-goal", "--env", "drone-sim", "--json"])
    assert r.exit_code == 0, r.output
    out = json.loads(r.stdout)
    assert out["protocol"] == "fly-to-marker" and out["flights"] == 9
    assert out["success_rate"] == 1.0 and out["final_position_error_cm"]["mean"] < 10


def test_lidarvel_reads_the_rangefinders_as_average_and_a_velocity_that_tracks_the_true_one(drone_data):
    from lssm_cli.config.normalise import Normaliser
    from lssm_cli.config.transforms import quat_to_matrix
    from lssm_cli.data.multirate import StepWindows
    from lssm_cli.data.sequences import Sequences, step_observations

    robot = load_robot_config(MOCAPVEL.with_name("drone-lidarvel.yaml"))
    seqs = Sequences.from_datasets([drone_data], robot=robot)
    assert seqs.obs_dim == 27 + 24 + 24 + 8 + 1 and seqs.goal_dim == 9
    eps = load_episodes(drone_data)
    est, true = [], []
    for ep in eps:
        obs = step_observations(robot, ep)
        feats = Normaliser(robot).features("lidar", obs["lidar"])
        rot = quat_to_matrix(ep.observations["mocap_pose"][:, -1, 3:])
        v_body = np.einsum("tji,tj->ti", rot, ep.observations["mocap_velocity"][:, -1])
        flying = ep.observations["mocap_pose"][:, -1, 2] > 0.2  # airborne (the PID also lands)
        flying[:20] = False  # and after the first lift-off
        est.append(feats[flying, 24:26])  # horizontal components
        true.append(v_body[flying, :2])
    est, true = np.concatenate(est), np.concatenate(true)
    corr = [np.corrcoef(est[:, k], true[:, k])[0, 1] for k in range(2)]
    print("LiDARVel velocity estimate vs true body velocity, correlation x, y:", np.round(corr, 3))
    assert min(corr) > 0.5
    # online: the runtime stacks the last 5 per-step scans as the offline assembly does
    windows = StepWindows(robot)
    ep = eps[0]
    online = [windows({"lidar": ep.observations["lidar"][t]})["lidar"] for t in range(12)]
    np.testing.assert_allclose(online[11], step_observations(robot, ep)["lidar"][11])
    np.testing.assert_allclose(online[1], np.stack([ep.observations["lidar"][0]] * 4 + [ep.observations["lidar"][1]]))
