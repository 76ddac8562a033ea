"""SAC baseline (stable-baselines3) on panda-sim: wrapper, training, safe checkpoints, runtime."""

import json

import gymnasium
import numpy as np
import pytest
import torch

pytest.importorskip("stable_baselines3")

from lssm_cli.config import Normaliser  # noqa: E402
from lssm_cli.control import sac  # noqa: E402
from lssm_cli.control.runtime import load_policy  # noqa: E402
from lssm_cli.envs import default_robot_config, make_env  # noqa: E402
from lssm_cli.errors import UsageError  # noqa: E402
from lssm_cli.models.checkpoint import CheckpointError, read_checkpoint, save_checkpoint  # noqa: E402

STEPS = 300  # one full round of 200 steps and a shorter one of 100
PARAMS = {"learning_starts": 100, "net_arch": [32, 32], "batch_size": 64}
FEATURES = 25  # joint angles 7, position 3, 6D orientation 6, goal position 3, goal 6D 6


@pytest.fixture(scope="module")
def one_thread():
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


@pytest.fixture(scope="module")
def trained(tmp_path_factory, one_thread):
    path = tmp_path_factory.mktemp("sac") / "policy.ckpt"
    progress = []
    model, summary = sac.learn_sac(
        "panda-sim", STEPS, path, seed=0, params=PARAMS,
        on_progress=lambda step, info: progress.append((step, info)),
    )
    return model, summary, path, progress


def test_train_uses_table_a5_and_exact_budget(trained):
    from stable_baselines3.common.type_aliases import TrainFrequencyUnit

    model, summary, path, progress = trained
    assert summary["env_steps"] == STEPS == model.num_timesteps
    assert summary["episodes"] == STEPS // 50  # 50-step episodes, no collisions
    # Table A.5 defaults where not overridden
    assert model.gamma == 0.99 and model.tau == 5e-3 and model.learning_rate == 3e-4
    assert model.buffer_size == 60_000 and model.learning_starts == 100
    assert model.batch_size == 64
    assert float(model.ent_coef_tensor) == pytest.approx(0.001)
    assert model.log_ent_coef is None  # fixed, not learned
    assert model.policy.actor.net_arch == [32, 32]
    assert model.observation_space.shape == (3 * FEATURES,)
    assert np.all(model.action_space.low == -1) and np.all(model.action_space.high == 1)
    hp = read_checkpoint(path).meta.hyperparameters
    assert hp["train_freq"] == 200 and hp["gradient_steps"] == 100
    # the last, shorter round (100 steps) got proportionally fewer updates
    assert model.train_freq.unit == TrainFrequencyUnit.STEP
    assert (model.train_freq.frequency, model.gradient_steps) == (100, 50)
    assert model._n_updates == 100 + 50
    assert [s for s, _ in progress] == [200, 300]
    assert progress[-1][1]["episodes"] == 6 and progress[-1][1]["return_mean"] < 0


def test_training_logs_a_record_per_report_beside_the_checkpoint(trained):
    """The SB3 callback logs through the trainer's ``TrainingLog``: a record where it reports
    progress, named by the checkpoint, with what ``on_progress`` got."""
    _, _, path, progress = trained
    records = [json.loads(line) for line in (path.parent / "metrics.jsonl").read_text().splitlines()]
    assert [(r["checkpoint"], r["algo"], r["step"]) for r in records] == [("policy.ckpt", "sac", 200), ("policy.ckpt", "sac", 300)]
    for r, (_, info) in zip(records, progress):
        assert {k: r[k] for k in ("episodes", "return_mean", "return_last")} == {k: info[k] for k in ("episodes", "return_mean", "return_last")}


def test_defaults_are_table_a5():
    hp = sac.resolve_params(None)
    assert hp["batch_size"] == 256 and hp["net_arch"] == [512, 512]
    assert hp["gamma"] == 0.99 and hp["ent_coef"] == 0.001 and hp["learning_rate"] == 3e-4
    assert hp["tau"] == 5e-3 and hp["learning_starts"] == 1000 and hp["buffer_size"] == 60_000
    assert (hp["train_freq"], hp["gradient_steps"], hp["frame_stack"]) == (200, 100, 3)
    with pytest.raises(UsageError, match="no parameter 'lr'"):
        sac.resolve_params({"lr": 1e-3})
    with pytest.raises(UsageError, match="tau"):
        sac.resolve_params({"tau": 0})


def test_checkpoint_meta(trained):
    _, _, path, _ = trained
    meta = read_checkpoint(path, kind="sac-policy").meta
    assert meta.kind == "sac-policy"
    assert meta.env_id == "lssm/PandaReach-v0"
    assert meta.robot_config == json.loads(default_robot_config("panda-sim").to_json())
    assert meta.frame_stack == 3 and meta.env_steps == STEPS
    assert meta.observation["dim"] == 3 * meta.observation["feature_dim"] == 3 * FEATURES
    assert meta.action.low == [-0.6] * 7 and meta.action.high == [0.6] * 7
    assert meta.actor.net_arch == [32, 32] and meta.actor.obs_dim == 75
    assert meta.wall_time_s > 0
    json.dumps(meta.model_dump(by_alias=True))  # plain JSON


def test_wrapper_stacks_and_scales(one_thread):
    env = sac.StackedFeatures(make_env("panda-sim"))
    try:
        assert env.observation_space.shape == (3 * FEATURES,)
        obs, _ = env.reset(seed=5)
        frames = obs.reshape(3, FEATURES)
        assert np.array_equal(frames[0], frames[1]) and np.array_equal(frames[1], frames[2])
        seen = [frames[0]]
        for a in (np.ones(7), -np.ones(7)):
            obs, *_ = env.step(a.astype(np.float32))
            seen.append(obs.reshape(3, FEATURES)[-1])
        assert np.array_equal(obs.reshape(3, FEATURES), np.stack(seen))
    finally:
        env.close()
    low, high = np.full(7, -0.6), np.full(7, 0.6)
    assert np.array_equal(sac.to_physical(np.ones(7), low, high), high)
    assert np.array_equal(sac.to_physical(-2 * np.ones(7), low, high), low)
    assert np.allclose(sac.to_physical(np.zeros(7), low, high), 0.0)


def test_reloaded_policy_acts_like_the_trained_model(trained):
    model, _, path, _ = trained
    policy = load_policy(path)
    assert isinstance(policy, sac.SACRuntime) and policy.name == "sac"
    json.dumps(policy.params())
    for k, v in model.policy.actor.state_dict().items():
        assert torch.equal(policy.actor.state_dict()[k], v)

    raw = make_env("panda-sim")
    wrapped = sac.StackedFeatures(make_env("panda-sim"))
    normaliser = Normaliser(default_robot_config("panda-sim"))
    low, high = np.full(7, -0.6), np.full(7, 0.6)
    try:
        obs, _ = raw.reset(seed=11)
        w_obs, _ = wrapped.reset(seed=11)
        policy.reset(np.random.default_rng(0), obs)
        steps = 0
        while True:
            u = policy.act(obs)
            assert policy.last_stacked.shape == (3 * FEATURES,)
            assert np.array_equal(policy.last_stacked, w_obs)
            assert np.array_equal(
                policy.last_stacked[-FEATURES:], normaliser.flatten(obs).astype(np.float32)
            )
            a, _ = model.predict(w_obs, deterministic=True)
            assert np.array_equal(u, sac.to_physical(a, low, high))
            assert u.shape == (7,) and np.all(np.abs(u) <= 0.6)
            obs, _, term, trunc, _ = raw.step(u)
            w_obs, _, w_term, w_trunc, _ = wrapped.step(a)
            assert (term, trunc) == (w_term, w_trunc)
            steps += 1
            if term or trunc:
                break
        assert 1 <= steps <= 50
    finally:
        raw.close()
        wrapped.close()


def test_stochastic_policy_is_seeded_by_rng(trained):
    _, _, path, _ = trained
    policy = load_policy(path, deterministic=False)
    mean_policy = load_policy(path)
    env = make_env("panda-sim")
    try:
        obs, _ = env.reset(seed=3)
        runs = []
        for seed in (1, 1, 2):
            policy.reset(np.random.default_rng(seed), obs)
            runs.append(np.stack([policy.act(obs) for _ in range(5)]))
        mean_policy.reset(np.random.default_rng(0), obs)
        mean = mean_policy.act(obs)
    finally:
        env.close()
    assert np.array_equal(runs[0], runs[1])
    assert not np.array_equal(runs[0], runs[2])
    assert not np.allclose(runs[0][0], mean)
    assert np.all(np.abs(np.concatenate(runs)) <= 0.6)


_RAN = []


def _record(x):
    _RAN.append(x)
    return x


class _Payload:
    def __reduce__(self):
        return (_record, ("code ran",))


def test_pickled_payloads_are_refused(trained, tmp_path):
    model, _, path, _ = trained
    meta = read_checkpoint(path).meta
    evil = tmp_path / "evil.ckpt"
    torch.save({"meta": json.dumps(meta.model_dump(by_alias=True)), "model": {"w": _Payload()}, "optimizer": None}, evil)
    with pytest.raises(CheckpointError, match="pickled"):
        read_checkpoint(evil)
    with pytest.raises(CheckpointError):
        load_policy(evil)
    # a whole pickled SB3 actor module instead of its state dict
    whole = tmp_path / "module.ckpt"
    torch.save({"meta": json.dumps(meta.model_dump(by_alias=True)), "model": model.policy.actor}, whole)
    with pytest.raises(CheckpointError, match="pickled"):
        read_checkpoint(whole)
    # SB3's own cloudpickle zip
    model.save(tmp_path / "sb3.zip")
    with pytest.raises(CheckpointError):
        read_checkpoint(tmp_path / "sb3.zip")
    assert _RAN == []


def test_architecture_mismatch_is_a_checkpoint_error(trained, tmp_path):
    model, _, path, _ = trained
    meta = read_checkpoint(path).meta
    meta.actor.net_arch = [64, 64]
    bad = tmp_path / "bad.ckpt"
    save_checkpoint(bad, meta, model.policy.actor)
    with pytest.raises(CheckpointError, match="damaged sac-policy"):
        load_policy(bad)


def test_bad_budget_is_a_usage_error(tmp_path):
    with pytest.raises(UsageError):
        sac.train_sac("panda-sim", 0, tmp_path / "p.ckpt")


HER_PARAMS = {"her": True, "learning_starts": 100, "net_arch": [32, 32], "batch_size": 32, "train_freq": 50,
              "gradient_steps": 10, "buffer_size": 1000}


@pytest.fixture(scope="module")
def trained_her(tmp_path_factory, one_thread):
    path = tmp_path_factory.mktemp("sac_her") / "policy.ckpt"
    model, summary = sac.learn_sac("panda-sim", STEPS, path, seed=0, params=HER_PARAMS)
    return model, summary, path


def test_sac_with_her_trains_on_the_goal_view_and_relabels(trained_her):
    from stable_baselines3 import HerReplayBuffer

    model, summary, path = trained_her
    assert summary["env_steps"] == STEPS and isinstance(model.replay_buffer, HerReplayBuffer)
    assert set(model.observation_space.spaces) == {"observation", "achieved_goal", "desired_goal"}
    assert model.observation_space["observation"].shape == (3 * 16,)  # state streams only: 7 + 3 + 6
    assert model.replay_buffer.n_sampled_goal == 4 and model._n_updates == STEPS // 50 * 10 - 20  # none before 100 steps
    batch = model.replay_buffer.sample(64, env=model.get_vec_normalize_env())  # real and relabelled goals
    assert batch.rewards.shape == (64, 1) and float(batch.rewards.max()) < 0
    meta = read_checkpoint(path).meta
    assert meta.hyperparameters["her"] is True and meta.observation["goal_streams"] == ["goal_position", "goal_orientation"]
    assert meta.actor.obs_dim == meta.observation["dim"] == 7 + 7 + 48


def test_reloaded_her_policy_acts_like_the_trained_model(trained_her):
    model, _, path = trained_her
    policy = load_policy(path)
    robot = default_robot_config("panda-sim")
    raw = make_env("panda-sim")
    goal_env = sac.GoalObservation(sac.NormalisedActions(make_env("panda-sim"), robot), 3)
    try:
        obs, _ = raw.reset(seed=11)
        g_obs, _ = goal_env.reset(seed=11)
        policy.reset(np.random.default_rng(0), obs)
        for _ in range(6):
            u = policy.act(obs)
            a, _ = model.predict(g_obs, deterministic=True)
            assert np.array_equal(u, sac.to_physical(a, np.full(7, -0.6), np.full(7, 0.6)))
            obs, *_ = raw.step(u)
            g_obs, *_ = goal_env.step(a)
    finally:
        raw.close()
        goal_env.close()


def test_her_settings_are_checked():
    assert sac.resolve_params({"her": "true"})["her"] is True
    assert sac.resolve_params(None)["her"] is False  # Table A.5 as the thesis ran it
    with pytest.raises(UsageError, match="her_strategy"):
        sac.resolve_params({"her_strategy": "random"})
    with pytest.raises(UsageError, match="her: Input should be a valid boolean"):
        sac.resolve_params({"her": "maybe"})


def test_learned_entropy_coefficient_reaches_sb3(tmp_path, one_thread):
    """ent_coef=auto_<init> and target_entropy (rl-zoo's reach settings tune the coefficient)
    reach SB3's SAC: a learned log coefficient started at init, tuned towards the target."""
    params = {"learning_starts": 100, "net_arch": [16], "batch_size": 16, "train_freq": 50, "gradient_steps": 5,
              "ent_coef": "auto_0.5", "target_entropy": -2}
    model, _ = sac.learn_sac("panda-sim", 150, tmp_path / "p.ckpt", seed=0, params=params)
    assert model.target_entropy == -2.0 and model.log_ent_coef is not None
    coef = float(model.log_ent_coef.detach().exp())
    assert coef != 0.5 and coef == pytest.approx(0.5, rel=0.05)  # 5 updates at lr 3e-4 moved it
    hp = read_checkpoint(tmp_path / "p.ckpt").meta.hyperparameters
    assert (hp["ent_coef"], hp["target_entropy"]) == ("auto_0.5", -2.0)


def test_entropy_settings_are_checked():
    assert sac.resolve_params({"ent_coef": "0.01"})["ent_coef"] == 0.01
    assert sac.resolve_params({"ent_coef": "auto"})["ent_coef"] == "auto"
    assert sac.resolve_params(None)["target_entropy"] == "auto"
    for bad in ("automatic", "auto_0", "auto_x", -0.1):
        with pytest.raises(UsageError, match="ent_coef: .*auto_<initial value > 0>"):
            sac.resolve_params({"ent_coef": bad})
    with pytest.raises(UsageError, match="target_entropy"):
        sac.resolve_params({"target_entropy": "high"})


def test_save_every_snapshots_the_actor_as_it_was_then(tmp_path, one_thread):
    """save_every=100 with rounds of 50: snapshots after 100 and 200 steps, the first the
    same actor as a 100-step fit with the same seed ends with."""
    params = {"learning_starts": 50, "net_arch": [16], "batch_size": 16, "train_freq": 50, "gradient_steps": 5}
    sac.learn_sac("panda-sim", 250, tmp_path / "p.ckpt", seed=0, params={**params, "save_every": 100})
    assert sorted(p.name for p in tmp_path.glob("*.ckpt")) == ["p-100.ckpt", "p-200.ckpt", "p.ckpt"]
    snaps = {n: read_checkpoint(tmp_path / f"p-{n}.ckpt", kind="sac-policy") for n in (100, 200)}
    assert [(snaps[n].meta.env_steps, snaps[n].meta.episodes) for n in (100, 200)] == [(100, 2), (200, 4)]
    sac.learn_sac("panda-sim", 100, tmp_path / "short" / "p.ckpt", seed=0, params=params)
    short = read_checkpoint(tmp_path / "short" / "p.ckpt").model_state
    final = read_checkpoint(tmp_path / "p.ckpt").model_state
    assert all(torch.equal(snaps[100].model_state[k], v) for k, v in short.items())
    assert not torch.equal(snaps[100].model_state["mu.weight"], snaps[200].model_state["mu.weight"])
    assert not torch.equal(snaps[200].model_state["mu.weight"], final["mu.weight"])
    assert isinstance(load_policy(tmp_path / "p-100.ckpt"), sac.SACRuntime)
    with pytest.raises(UsageError, match="multiple of train_freq"):
        sac.resolve_params({"save_every": 120, "train_freq": 50})


class _StopsAtTwo(gymnasium.Env):
    """Terminates (a safety stop) at its second step."""

    observation_space = gymnasium.spaces.Box(-1, 1, (1,))
    action_space = gymnasium.spaces.Box(-1, 1, (1,))

    def reset(self, *, seed=None, options=None):
        self.t = 0
        return np.zeros(1, np.float32), {}

    def step(self, action):
        self.t += 1
        return np.zeros(1, np.float32), -1.0, self.t == 2, False, {"collision": self.t == 2}


def test_safety_stops_become_truncations_sb3_bootstraps_over():
    from stable_baselines3.common.vec_env import DummyVecEnv

    venv = DummyVecEnv([lambda: sac.SafetyStopsAsTruncations(_StopsAtTwo())])
    venv.reset()
    _, _, dones, infos = venv.step(np.zeros((1, 1)))
    assert not dones[0]
    _, rewards, dones, infos = venv.step(np.zeros((1, 1)))
    # an episode end SB3 takes for a time limit: its targets bootstrap the next value
    assert dones[0] and infos[0]["TimeLimit.truncated"] and infos[0]["safety_stop"] and rewards[0] == -1
    robot = default_robot_config("panda-sim")
    for her in (False, True):
        env, _ = sac._training_env("lssm/PandaReach-v0", robot, sac.resolve_params({"safety_stop": "truncation", "her": her}))
        try:
            chain = [env]
            while hasattr(chain[-1], "env"):
                chain.append(chain[-1].env)
            assert any(isinstance(e, sac.SafetyStopsAsTruncations) for e in chain)
        finally:
            env.close()
    assert sac.resolve_params(None)["safety_stop"] == "terminal"  # Table A.5: the env's terminations


def test_training_leaves_no_folder_in_the_temp_dir(tmp_path, monkeypatch, one_thread):
    """SB3's default logger makes an SB3-<date> folder in the temp dir at every learn()."""
    import tempfile

    temp = tmp_path / "tmp"
    temp.mkdir()
    monkeypatch.setattr(tempfile, "tempdir", str(temp))
    sac.train_sac("panda-sim", 50, tmp_path / "p.ckpt", seed=0, params=PARAMS)
    assert [p.name for p in temp.iterdir() if p.name.startswith("SB3-")] == []
