"""``lssm export``: the exported step (torch module, ONNX in onnxruntime, torch.export) against
the library's filter + policy, the runtime in panda-sim against ``lssm evaluate``, the files."""

import hashlib
import importlib.util
import json
import subprocess
import sys

import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from lssm_cli.cli.main import app
from lssm_cli.config import Normaliser, builtin_robot_config
from lssm_cli.config.robot import RobotConfig
from lssm_cli.control.mbac import MBACRuntime
from lssm_cli.control.runtime import load_policy, make_collection_policy
from lssm_cli.deploy.export import export_checkpoint, load_exportable
from lssm_cli.deploy.graph import ObservationNormaliser, build_graphs, observation_layout
from lssm_cli.envs import default_robot_config, make_env
from lssm_cli.errors import MissingExtraError, UsageError
from lssm_cli.models.checkpoint import ModelMeta, save_checkpoint
from lssm_cli.models.deploy import FastFilter
from lssm_cli.run.collect import episode_seeds, run_episode
from lssm_cli.run.policy_eval import evaluate_policy

ort = pytest.importorskip("onnxruntime")
pytestmark = pytest.mark.usefixtures("one_thread")
TOL = 1e-4


def runtime_module(out):
    """``run_policy.py`` of an export directory, imported from there."""
    spec = importlib.util.spec_from_file_location(f"run_policy_{abs(hash(str(out)))}", out / "run_policy.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def flat(robot, obs) -> np.ndarray:
    return np.concatenate([np.asarray(obs[p["name"]], np.float32).reshape(-1) for p in observation_layout(robot)])[None]


def record(env_name, episodes, seed=7):
    """Episodes of the random policy: (observations per step, actions)."""
    env = make_env(env_name)
    policy = make_collection_policy("random", default_robot_config(env_name))
    out = []
    for i in range(episodes):
        env_seed, rng = episode_seeds(seed, i)
        ep = run_episode(env, policy, env_seed, rng)
        out.append(([{k: v[t] for k, v in ep.observations.items()} for t in range(len(ep.actions) + 1)], ep.actions))
    env.close()
    return out


class ExportedAsPolicy:
    """``run_policy.ExportedPolicy`` behind the collector's ``CollectionPolicy`` protocol."""

    name = "exported"

    def __init__(self, module, out):
        self.policy = module.ExportedPolicy(out)

    def params(self):
        return {}

    def reset(self, rng, observation):
        self.policy.reset()

    def act(self, observation):
        return self.policy.act(observation)


@pytest.fixture(scope="module")
def exported(tmp_path_factory, mbac_checkpoint):
    """A random-weight MBAC policy for panda-sim and its export (both formats) by ``lssm
    export --json``."""
    tmp = tmp_path_factory.mktemp("export")
    ckpt = mbac_checkpoint(tmp / "policy.ckpt")
    r = CliRunner().invoke(app, ["export", str(ckpt), "--out", str(tmp / "out"), "--json"])
    assert r.exit_code == 0, r.output
    return ckpt, tmp / "out", json.loads(r.stdout)


def library_rollout(ckpt, episodes, fast):
    """The library's filter (``FastFilter`` or the model's ``filter_step``) + the policy's
    mean action on recorded observations and actions: (actions, [z, s, h, c]) per step."""
    rt = MBACRuntime.from_checkpoint(ckpt, fast_filter=fast)
    norm, agent = rt.norm, rt.agent
    actions, beliefs = [], []
    for observations, recorded in episodes:
        rt.filter.reset()
        prev = torch.zeros(1, agent.model.act_dim)
        for t, obs in enumerate(observations[:-1]):
            if t:
                prev = torch.as_tensor(norm.normalise_action(recorded[t - 1]), dtype=torch.float32)[None]
            state = rt.filter.step(prev[0].numpy(), norm.flatten(obs, goal=False))
            g = torch.as_tensor(norm.flatten(obs, goal=True), dtype=torch.float32)[None]
            with torch.inference_mode():
                u = agent.act(torch.as_tensor(state, dtype=torch.float32)[None], g, prev, sample=False)
            actions.append(norm.denormalise_action(u[0].numpy()))
            if isinstance(rt.filter, FastFilter):
                h, c = rt.filter.v_h, rt.filter.r_c
            else:
                h, c = (m.reshape(-1).numpy() for m in rt.filter._belief.memory)
            beliefs.append(np.concatenate([state, h, c]))
    return np.stack(actions), np.stack(beliefs)


def exported_rollout(step_fn, init_fn, episodes, robot):
    actions, beliefs = [], []
    for observations, recorded in episodes:
        for t, obs in enumerate(observations[:-1]):
            x = flat(robot, obs)
            a, b = init_fn(x) if t == 0 else step_fn(x, recorded[t - 1][None].astype(np.float32), b)
            actions.append(np.asarray(a)[0])
            beliefs.append(np.asarray(b)[0])
    return np.stack(actions), np.stack(beliefs)


@pytest.fixture(scope="module")
def panda_episodes():
    return record("panda-sim", 5)  # 5 x 50 = 250 steps


def _runners(ckpt, out):
    """The exported step three ways: the torch module, onnxruntime, torch.export."""
    _, robot, model, agent = load_exportable(ckpt)
    init, step = build_graphs(robot, model, agent)
    t = lambda fn: lambda *a: [v.numpy() for v in fn(*(torch.from_numpy(np.asarray(x)) for x in a))]  # noqa: E731
    sessions = {n: ort.InferenceSession(str(out / f"{n}.onnx"), providers=["CPUExecutionProvider"]) for n in ("init", "step")}
    pt2 = {n: torch.export.load(str(out / f"{n}.pt2")).module() for n in ("init", "step")}
    with torch.no_grad():
        return robot, {
            "torch": (t(init), t(step)),
            "onnxruntime": (lambda x: sessions["init"].run(None, {"observation": x}),
                            lambda x, u, b: sessions["step"].run(None, {"observation": x, "prev_action": u, "belief": b})),
            "pt2": (t(pt2["init"]), t(pt2["step"])),
        }


@pytest.mark.parametrize("fast", [True, False], ids=["FastFilter", "eager"])
def test_exported_step_equals_the_library_filter_and_policy(exported, panda_episodes, fast):
    ckpt, out, _ = exported
    want_u, want_b = library_rollout(ckpt, panda_episodes, fast)
    assert len(want_u) >= 200 and np.abs(np.diff(want_u, axis=0)).max() > 1e-2  # the actions move
    robot, runners = _runners(ckpt, out)
    for name, (init_fn, step_fn) in runners.items():
        with torch.no_grad():
            got_u, got_b = exported_rollout(step_fn, init_fn, panda_episodes, robot)
        assert np.abs(got_u - want_u).max() <= TOL, name
        assert np.abs(got_b[:, : want_b.shape[1]] - want_b).max() <= TOL, name


def test_exported_runtime_gets_the_return_of_evaluate(exported):
    ckpt, out, _ = exported
    env = make_env("panda-sim")
    mine, _ = evaluate_policy(ExportedAsPolicy(runtime_module(out), out), env, episodes=2, seed=0)
    theirs, _ = evaluate_policy(load_policy(ckpt), env, episodes=2, seed=0)
    env.close()
    np.testing.assert_allclose(mine["returns"], theirs["returns"], rtol=1e-5, atol=1e-5)


def test_graphs_hold_no_recurrent_module_and_no_randomness(exported):
    import onnx

    _, out, _ = exported
    for name in ("init", "step"):
        ops = {n.op_type for n in onnx.load(str(out / f"{name}.onnx")).graph.node}
        assert not ops & {"LSTM", "GRU", "RNN", "RandomNormal", "RandomNormalLike", "RandomUniform", "RandomUniformLike", "Multinomial"}, ops
        targets = {str(n.target) for n in torch.export.load(str(out / f"{name}.pt2")).graph.nodes if n.op == "call_function"}
        assert not [t for t in targets if any(w in t for w in ("lstm", "gru", "rand", "normal", "bernoulli"))], targets


def test_manifest_describes_the_robot_and_the_checkpoint(exported):
    ckpt, out, summary = exported
    m = json.loads((out / "manifest.json").read_text())
    robot = builtin_robot_config("panda-sim")
    assert m["checkpoint"]["sha256"] == hashlib.sha256(ckpt.read_bytes()).hexdigest() == summary["checkpoint_sha256"]
    assert RobotConfig.model_validate(m["robot_config"]) == robot
    assert [s["name"] for s in m["observation"]["streams"]] == [s.name for s in robot.streams]
    assert m["observation"]["size"] == sum(s["size"] for s in m["observation"]["streams"]) == len(m["observation"]["example"])
    assert m["control_period"] == robot.control_period
    assert (m["actions"]["low"], m["actions"]["high"]) == (robot.action_low, robot.action_high)
    assert m["lssm_version"] and m["graphs"]["step"]["onnx"] == "step.onnx" and m["graphs"]["step"]["pt2"] == "step.pt2"
    assert sorted(summary["files"]) == ["init.onnx", "init.pt2", "manifest.json", "run_policy.py", "step.onnx", "step.pt2"]


def test_run_policy_needs_only_numpy_and_onnxruntime(exported, panda_episodes):
    """run_policy.py in a fresh interpreter that cannot import torch or lssm_cli: the actions
    of --jsonl equal those of the library's runtime on the same observations, and a reset
    line starts the episode again."""
    ckpt, out, _ = exported
    observations, _ = panda_episodes[0]
    lines = [json.dumps({k: np.asarray(v).tolist() for k, v in obs.items()}) for obs in observations[:5]]
    lines += ['{"reset": true}'] + lines  # a new episode: the same actions again
    code = ("import runpy, sys\nsys.modules['torch'] = sys.modules['lssm_cli'] = None  # importing either fails\n"
            "sys.argv = [sys.argv[1], sys.argv[2], '--jsonl']\nrunpy.run_path(sys.argv[0], run_name='__main__')\n")
    proc = subprocess.run([sys.executable, "-c", code, str(out / "run_policy.py"), str(out)], input="\n".join(lines) + "\n",
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0, proc.stderr
    got = np.array([json.loads(line) for line in proc.stdout.splitlines()])
    assert got.shape == (10, 7)
    np.testing.assert_array_equal(got[5:], got[:5])
    got = got[:5]
    rt = MBACRuntime.from_checkpoint(ckpt)
    rt.reset(np.random.default_rng(0), None)
    want = np.stack([rt.act(obs) for obs in observations[:5]])
    assert np.abs(got - want).max() <= TOL


def test_control_loop_paces_and_sends_the_safe_action_last(exported):
    _, out, _ = exported
    module = runtime_module(out)
    policy = module.ExportedPolicy(out)
    example = np.asarray(policy.manifest["observation"]["example"], np.float32)
    sent = []
    stats = module.control_loop(policy, lambda: example, sent.append, period=0.002, steps=5)
    assert stats["steps"] == 5 and len(sent) == 6 and stats["act_us_max"] > 0
    np.testing.assert_array_equal(sent[-1], np.zeros(7, np.float32))  # panda's limits hold 0: stop

    def fail():
        raise RuntimeError("sensor lost")

    sent.clear()
    with pytest.raises(RuntimeError):
        module.control_loop(policy, fail, sent.append, period=0.002)
    assert len(sent) == 1  # the safe action, even on an error


def test_a_model_checkpoint_exports_its_filter(tmp_path, mbac_checkpoint):
    policy = tmp_path / "p.ckpt"
    mbac_checkpoint(policy, switching="concrete")
    ck, robot, model, _ = load_exportable(policy)
    meta = ModelMeta(model=model.name, fit_config=ck.meta.model_fit_config, dims=ck.meta.model_dims, step=3, seed=0,
                     robot_config=ck.meta.robot_config)
    save_checkpoint(tmp_path / "m.ckpt", meta, model)
    summary = export_checkpoint(tmp_path / "m.ckpt", tmp_path / "out", formats="pt2")
    assert summary["output"] == "state" and summary["files"] == ["init.pt2", "manifest.json", "run_policy.py", "step.pt2"]
    init, step = (torch.export.load(str(tmp_path / "out" / f"{n}.pt2")).module() for n in ("init", "step"))
    ref = MBACRuntime.from_checkpoint(policy, fast_filter=False).filter
    norm = Normaliser(robot)
    observations, actions = record("panda-sim", 1)[0]
    ref.reset()
    with torch.no_grad():
        for t, obs in enumerate(observations[:20]):
            u = norm.normalise_action(actions[t - 1]) if t else None
            want = ref.step(u, norm.flatten(obs, goal=False))
            x = torch.from_numpy(flat(robot, obs))
            state, b = init(x) if t == 0 else step(x, torch.as_tensor(actions[t - 1], dtype=torch.float32)[None], b)
            assert np.abs(state[0].numpy() - want).max() <= TOL


def _streams_config():
    """A robot with every transform, a stream stacked at 4 per step, and a stream not clipped."""
    ranges = lambda n: [[-1.0, 1.0]] * n  # noqa: E731
    return RobotConfig.model_validate({
        "name": "all", "control_period": 0.1, "actions": [{"name": "a", "low": -2.0, "high": 1.0}],
        "streams": [
            {"name": "p", "dim": 2, "period": 0.025, "ranges": [[0.0, 4.0], [-3.0, 3.0]], "clip": False},
            {"name": "qw", "dim": 4, "period": 0.1, "transform": "quat_wxyz_to_rot6d", "ranges": ranges(6)},
            {"name": "pose", "dim": 7, "period": 0.1, "transform": "pose_xyzw_to_body_pos_rot6d", "ranges": ranges(9)},
            {"name": "world", "dim": 7, "period": 0.1, "transform": "pose_xyzw_to_pos_rot6d", "ranges": ranges(9), "goal": True},
            {"name": "lidar", "dim": 24, "period": 0.1, "window": 5, "transform": "lidar24_wma_velocity", "ranges": ranges(27)},
        ]})


@pytest.mark.parametrize("name", ["panda-sim", "drone-sim", "all-transforms"])
def test_observation_normaliser_equals_normaliser_flatten(name):
    robot = _streams_config() if name == "all-transforms" else builtin_robot_config(name)
    rng = np.random.default_rng(0)
    obs = {s.name: rng.uniform(-3, 3, robot.obs_shape(s)) for s in robot.streams}
    norm = Normaliser(robot)
    x, g = ObservationNormaliser(robot)(torch.from_numpy(flat(robot, obs)))
    np.testing.assert_allclose(x[0].numpy(), norm.flatten(obs, goal=False), atol=1e-5)
    if g.shape[1]:
        np.testing.assert_allclose(g[0].numpy(), norm.flatten(obs, goal=True), atol=1e-5)


def test_only_slds_dvbf_models_export(tmp_path, mbac_checkpoint):
    with pytest.raises(UsageError, match="handles an SLDS-DVBF .* holds a rssm model"):
        export_checkpoint(mbac_checkpoint(tmp_path / "r.ckpt", model="rssm"), tmp_path / "out")
    with pytest.raises(UsageError, match="init_steps=2"):
        export_checkpoint(mbac_checkpoint(tmp_path / "k.ckpt", init_steps=2), tmp_path / "out")
    assert not (tmp_path / "out").exists()


def test_cli_errors_are_one_line(tmp_path, exported, monkeypatch):
    ckpt, out, _ = exported
    runner = CliRunner()
    cases = [
        (["export", str(ckpt), "--out", str(out)], "directory exists and is not empty; pass --overwrite"),
        (["export", str(ckpt), "--out", str(tmp_path / "o"), "--format", "tf"], "--format takes onnx, pt2 (comma-separated), got 'tf'"),
    ]
    (tmp_path / "other").mkdir()
    (tmp_path / "other" / "keep.txt").write_text("x")
    cases.append((["export", str(ckpt), "--out", str(tmp_path / "other"), "--overwrite"], "not an lssm export directory"))
    for args, message in cases:
        r = runner.invoke(app, args)
        assert r.exit_code == 2 and message in r.output and len(r.output.strip().splitlines()) == 1, r.output
    monkeypatch.setitem(sys.modules, "onnxruntime", None)
    r = runner.invoke(app, ["export", str(ckpt), "--out", str(tmp_path / "o")])
    assert r.exit_code == 1 and "pip install 'lssm[export]'" in r.output and len(r.output.strip().splitlines()) == 1
    assert not (tmp_path / "o").exists()
    with pytest.raises(MissingExtraError):
        export_checkpoint(ckpt, tmp_path / "o", formats="onnx")


@pytest.mark.slow
def test_exported_runtime_gets_the_return_of_lssm_evaluate_on_the_evaluation_seeds(exported):
    ckpt, out, _ = exported
    r = CliRunner().invoke(app, ["evaluate", str(ckpt), "--env", "panda-sim", "--episodes", "10", "--seed", "3", "--json"])
    assert r.exit_code == 0, r.output
    want = json.loads(r.stdout)
    env = make_env("panda-sim")
    mine, _ = evaluate_policy(ExportedAsPolicy(runtime_module(out), out), env, episodes=10, seed=3)
    env.close()
    np.testing.assert_allclose(mine["returns"], want["returns"], rtol=1e-5, atol=1e-5)
    assert mine["return_mean"] == pytest.approx(want["return_mean"], rel=1e-5)


DRONE_MBAC = dict(prev_actions=2, ramp=8, hindsight_goals=0.5)  # the drone's env preset (``ENV_PRESETS``)


@pytest.mark.slow
@pytest.mark.parametrize("env_name,mbac,model", [
    ("drone-sim", DRONE_MBAC, {}),
    ("panda-sim", {"prev_actions": 1}, {"switching": "concrete"}),
    ("panda-sim", {}, {"mixing": "sigmoid", "blocks": 0}),
], ids=["drone-ramp-windows", "panda-concrete-prev-actions", "panda-sigmoid-0-blocks"])
def test_variants_export_with_parity_in_closed_loop(tmp_path, mbac_checkpoint, env_name, mbac, model):
    """Multi-rate and windowed streams, the ramp and previous actions, Concrete switching and
    the sigmoid mixing: the exported runtime acts as the library's in its env."""
    ckpt = mbac_checkpoint(tmp_path / "p.ckpt", env=env_name, mbac=mbac, **model)
    export_checkpoint(ckpt, tmp_path / "out", formats="onnx")
    module = runtime_module(tmp_path / "out")
    env = make_env(env_name)
    ours, theirs = ExportedAsPolicy(module, tmp_path / "out"), load_policy(ckpt)
    for i in range(2):
        env_seed, _ = episode_seeds(0, i)
        obs, _ = env.reset(seed=env_seed)
        ours.reset(None, obs)
        theirs.reset(np.random.default_rng(0), obs)
        for _ in range(60):
            a, b = ours.act(obs), theirs.act(obs)
            assert np.abs(a - b).max() <= TOL
            obs, _, term, trunc, _ = env.step(b.astype(np.float32))
            if term or trunc:
                break
    env.close()
