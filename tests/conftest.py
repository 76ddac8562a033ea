from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
EXAMPLES = ROOT / "examples"


@pytest.fixture
def one_thread():
    """Torch on one thread for the test (tiny networks run faster so, and robust to a busy
    machine); the previous count restored after."""
    import torch

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


@pytest.fixture
def panda_config():
    from lssm_cli.config import builtin_robot_config

    return builtin_robot_config("panda-sim")


def synthetic_episode(robot, steps, rng, terminated=False, seed=None):
    """An episode of random values shaped like ``robot``'s streams (raw units)."""
    import numpy as np

    from lssm_cli.data import Episode

    obs = {s.name: rng.standard_normal((steps + 1, s.dim)) for s in robot.streams}
    term = np.zeros(steps, bool)
    trunc = np.zeros(steps, bool)
    (term if terminated else trunc)[-1] = True
    return Episode(
        observations=obs,
        actions=rng.uniform(-0.6, 0.6, (steps, robot.action_dim)).astype(np.float32),
        rewards=-rng.random(steps),
        terminations=term,
        truncations=trunc,
        infos={"position_error": rng.random(steps + 1), "collision": np.zeros(steps + 1, bool)},
        seed=seed,
    )


@pytest.fixture
def make_episode():
    return synthetic_episode


@pytest.fixture
def write_dataset(panda_config):
    """Write ``episodes`` synthetic panda-sim episodes of ``steps`` steps to ``path``."""
    import numpy as np

    from lssm_cli.data import DatasetWriter

    def write(path, episodes, steps=20, env_id="lssm/PandaReach-v0"):
        rng = np.random.default_rng(0)
        with DatasetWriter(path, robot_config=panda_config, env_id=env_id, policy="random") as w:
            for _ in range(episodes):
                w.add(synthetic_episode(panda_config, steps, rng))
        return path

    return write


@pytest.fixture
def poison():
    """Set values of a dataset file in place: ``poison(path, {"episode_1/rewards": (3, nan)})``."""

    def set_values(path, values):
        import h5py

        with h5py.File(path, "a") as f:
            for name, (index, value) in values.items():
                f[name][index] = value
        return path

    return set_values


@pytest.fixture
def lock_holder():
    """``hold(path)`` starts a real process that holds ``output_lock(path)`` until killed
    (``.kill()``; all are killed at teardown) and returns it once the lock is held."""
    import os
    import subprocess
    import sys

    code = ("import sys, time\nfrom lssm_cli.outputs import output_lock\n"
            "with output_lock(sys.argv[1]):\n    print('locked', flush=True)\n    time.sleep(600)\n")
    env = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    procs = []

    def hold(path):
        p = subprocess.Popen([sys.executable, "-c", code, str(path)], stdout=subprocess.PIPE, env=env)
        procs.append(p)
        assert p.stdout.readline().strip() == b"locked"
        return p

    yield hold
    for p in procs:
        p.kill()
        p.wait()


@pytest.fixture
def kill_once_saved():
    """``kill(args, out, step)`` runs ``lssm ARGS`` in a real process, SIGKILLs it once the
    checkpoint ``out`` holds ``step`` or later (within 60 s) and returns the step ``out`` then
    holds (a multiple of the run's checkpoint interval)."""
    import os
    import signal
    import subprocess
    import sys
    import time

    from lssm_cli.models.checkpoint import read_checkpoint

    env = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))

    def kill(args, out, step):
        p = subprocess.Popen([sys.executable, "-m", "lssm_cli", *map(str, args)], env=env,
                             stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
        deadline, seen = time.monotonic() + 60, 0
        while time.monotonic() < deadline and seen < step and p.poll() is None:
            time.sleep(0.1)
            if out.exists():
                try:
                    seen = read_checkpoint(out).meta.step
                except Exception:  # noqa: BLE001  (being replaced)
                    pass
        p.send_signal(signal.SIGKILL)
        p.wait(10)
        assert seen >= step, p.stderr.read().decode()
        return read_checkpoint(out).meta.step

    return kill


def write_mbac_checkpoint(path, env="panda-sim", model="slds-dvbf", mbac=None, **model_params):
    """An MBAC policy checkpoint with random weights (small presets, ``mbac`` overriding the
    MBAC settings) for ``env``'s robot."""
    import json

    import torch

    from lssm_cli.config import Normaliser
    from lssm_cli.control.mbac import build_agent, resolve_params
    from lssm_cli.data.multirate import StepWindows
    from lssm_cli.envs import default_robot_config, make_env, resolve_env_id
    from lssm_cli.models.checkpoint import MBACPolicyMeta, ModelDims, save_checkpoint
    from lssm_cli.models.train import FitConfig, build_model

    robot = default_robot_config(env)
    e = make_env(env)
    obs = StepWindows(robot)(e.reset(seed=0)[0])
    e.close()
    norm = Normaliser(robot)
    obs_dim, goal_dim = norm.flatten(obs, goal=False).size, norm.flatten(obs, goal=True).size
    config = FitConfig(model=model, params=model_params)
    state = build_model(config, obs_dim, robot.action_dim, goal_dim).state_dim
    meta = MBACPolicyMeta(env_id=resolve_env_id(env), step=0, seed=0, params=resolve_params("small", mbac or {}).model_dump(),
                          model_checkpoint="-", model_kind=model, model_step=0, model_fit_config=config.model_dump(),
                          model_dims=ModelDims(obs=obs_dim, act=robot.action_dim, goal=goal_dim, state=state),
                          robot_config=json.loads(robot.to_json()))
    torch.manual_seed(0)
    save_checkpoint(path, meta, build_agent(meta, path))
    return path


@pytest.fixture(scope="session")
def mbac_checkpoint():
    """``write(path, env="panda-sim", model="slds-dvbf", mbac=None, **model_params)``
    (``write_mbac_checkpoint``)."""
    return write_mbac_checkpoint
