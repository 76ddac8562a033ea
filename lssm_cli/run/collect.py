"""Episode collection: run a policy in an environment and commit episodes to a dataset.

Episode ``i`` of a run with base seed ``S`` always gets the seeds derived from
``SeedSequence([S, i])``, for the env reset and for the policy alike, so the data does not
depend on the number of worker processes, nor on whether they run on Ray
(``RayEpisodes``); episodes are committed in index order by the driver alone.
"""

from __future__ import annotations

import multiprocessing as mp
import time
from collections.abc import Callable, Iterator, Mapping
from contextlib import contextmanager
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any, Optional

import numpy as np

from lssm_cli.config.robot import RobotConfig
from lssm_cli.control.runtime import make_collection_policy
from lssm_cli.data.store import DatasetWriter, Episode
from lssm_cli.envs import make_env
from lssm_cli.errors import LssmError, MissingExtraError


@dataclass(frozen=True)
class CollectSpec:
    """Everything a worker needs to reproduce an episode from its index."""

    env: str
    robot_config: RobotConfig
    policy: str
    policy_params: Mapping[str, Any]
    seed: int


def episode_seeds(base_seed: int, index: int) -> tuple[int, np.random.Generator]:
    """(env reset seed, policy generator) of episode ``index``."""
    ss = np.random.SeedSequence([base_seed, index])
    env_ss, policy_ss = ss.spawn(2)
    return int(env_ss.generate_state(1)[0]), np.random.default_rng(policy_ss)


def _scalar_infos(info: Mapping[str, Any]) -> dict[str, Any]:
    return {k: v for k, v in info.items() if np.ndim(v) == 0 and isinstance(v, (bool, int, float, np.number, np.bool_))}


def run_episode(env, policy, env_seed: int, rng: np.random.Generator) -> Episode:
    """Roll ``policy`` in ``env`` from ``reset(seed=env_seed)`` until it ends."""
    obs, info = env.reset(seed=env_seed)
    policy.reset(rng, obs)
    if hasattr(policy, "reset_info"):  # privileged reset info for scripted collection (``ReachPolicy``)
        policy.reset_info(info)
    observations = {k: [np.asarray(v)] for k, v in obs.items()}
    infos = {k: [v] for k, v in _scalar_infos(info).items()}
    measurements: dict[str, list[tuple[np.ndarray, np.ndarray]]] = {}

    def record(info) -> None:  # native-rate measurements, when the env reports them
        for k, (times, values) in info.get("measurements", {}).items():
            measurements.setdefault(k, []).append((np.asarray(times), np.asarray(values)))

    record(info)
    actions, rewards, terms, truncs = [], [], [], []
    while True:
        a = np.asarray(policy.act(obs), dtype=np.float32)
        obs, r, terminated, truncated, info = env.step(a)
        record(info)
        for k, v in obs.items():
            observations[k].append(np.asarray(v))
        step_infos = _scalar_infos(info)
        for k in list(infos):
            if k in step_infos:
                infos[k].append(step_infos[k])
            else:
                del infos[k]
        actions.append(a)
        rewards.append(float(r))
        terms.append(bool(terminated))
        truncs.append(bool(truncated))
        if terminated or truncated:
            break
    return Episode(
        observations={k: np.stack(v) for k, v in observations.items()},
        actions=np.stack(actions),
        rewards=np.asarray(rewards),
        terminations=np.asarray(terms),
        truncations=np.asarray(truncs),
        infos={k: np.asarray(v) for k, v in infos.items()},
        measurements={k: (np.concatenate([t for t, _ in parts]), np.concatenate([v for _, v in parts]))
                      for k, parts in measurements.items()},
        step_times=np.asarray(infos["time"], dtype=np.float64) if "time" in infos else None,
        seed=env_seed,
    )


class _Worker:
    """One environment and policy, built once per process (or given: then not closed)."""

    def __init__(self, spec: CollectSpec, env=None, policy=None):
        self.spec, self._own_env = spec, env is None
        self.env = make_env(spec.env, robot_config=spec.robot_config) if env is None else env
        self.policy = make_collection_policy(spec.policy, spec.robot_config, spec.policy_params) if policy is None else policy

    def episode(self, index: int) -> Episode:
        env_seed, rng = episode_seeds(self.spec.seed, index)
        return run_episode(self.env, self.policy, env_seed, rng)

    def close(self) -> None:
        if self._own_env:
            self.env.close()


_WORKER: Optional[_Worker] = None


def _init_worker(spec: CollectSpec) -> None:
    global _WORKER
    _WORKER = _Worker(spec)


def _work(index: int) -> Episode:
    assert _WORKER is not None
    return _WORKER.episode(index)


def ray_connect(address: str) -> tuple[Any, bool]:
    """The ``ray`` module, initialised at ``address`` (``local``, ``auto``, ``HOST:PORT``)
    unless it already is, and whether this call started it. Needs the ``ray`` extra."""
    try:
        import ray
    except ImportError:
        raise MissingExtraError("--ray", "ray") from None
    if ray.is_initialized():
        return ray, False
    try:
        ray.init(address=address, include_dashboard=False, log_to_driver=False, configure_logging=False)
    except (ConnectionError, ValueError, RuntimeError) as e:
        raise LssmError(f"--ray {address}: cannot reach Ray: {' '.join(str(e).split())}") from None
    return ray, True


@contextmanager
def ray_session(address: str | None) -> Iterator[None]:
    """Ray initialised at ``address`` for the block, so that every collection in it shares
    one instance (shut down at the end if the block started it); none: nothing."""
    if address is None:
        yield
        return
    ray, started = ray_connect(address)
    try:
        yield
    finally:
        if started and ray.is_initialized():
            ray.shutdown()


class RayEpisodes:
    """Episodes computed by Ray actors, each holding one env and policy (``_Worker``), on the
    Ray instance at ``address`` (``local``: a new local one, ``auto``: the cluster
    ``RAY_ADDRESS`` or ``ray start`` names) or on one already initialised; ``actors``
    (default: the CPUs Ray offers) at most. A worker process that dies is restarted and
    its episode run again (Ray's ``max_restarts``, ``max_task_retries``, at most
    ``RAY_RETRIES`` times): the same episode, as it is seeded from its index. An error
    inside an episode reaches the driver as one ``LssmError``. A policy checkpoint is passed
    by its absolute path: on a cluster it must exist at that path on every node. Needs the
    ``ray`` extra."""

    RAY_RETRIES = 3

    def __init__(self, spec: CollectSpec, address: str = "local", actors: int | None = None):
        if Path(spec.policy).exists():
            spec = replace(spec, policy=str(Path(spec.policy).resolve()))
        ray, self.started = ray_connect(address)
        self.ray, self.spec = ray, spec
        self.size = actors or max(int(ray.available_resources().get("CPU", 1)), 1)
        self.remote = ray.remote(num_cpus=1, max_restarts=self.RAY_RETRIES, max_task_retries=self.RAY_RETRIES)(_Worker)
        self.actors: list[Any] = []

    def episodes(self, indices: range) -> Iterator[Episode]:
        """Episodes for ``indices``, in order; at most two in flight per actor."""
        ray = self.ray
        self.actors = [self.remote.remote(self.spec) for _ in range(min(self.size, len(indices)))]
        todo, pending, done = iter(indices), {}, {}
        try:
            def submit(actor) -> None:
                i = next(todo, None)
                if i is not None:
                    pending[actor.episode.remote(i)] = (i, actor)

            for actor in self.actors * 2:
                submit(actor)
            for want in indices:
                while want not in done:
                    ready, _ = ray.wait(list(pending), num_returns=1)
                    i, actor = pending.pop(ready[0])
                    done[i] = self._get(ready[0], i)
                    submit(actor)
                yield done.pop(want)
        finally:
            for actor in self.actors:
                ray.kill(actor, no_restart=True)
            self.actors = []

    def _get(self, ref, index: int) -> Episode:
        """The episode behind ``ref``; Ray's multi-line errors as one ``LssmError``."""
        exc = self.ray.exceptions
        try:
            return self.ray.get(ref)
        except exc.RayTaskError as e:
            cause = e.cause
            if isinstance(cause, LssmError):
                raise cause from None
            raise LssmError(f"episode {index}: {type(cause).__name__}: {' '.join(str(cause).split())}") from None
        except exc.RayActorError:
            raise LssmError(f"episode {index}: its Ray worker died {self.RAY_RETRIES + 1} times") from None

    def close(self) -> None:
        if self.started and self.ray.is_initialized():
            self.ray.shutdown()


def generate_episodes(
    spec: CollectSpec, indices: range, workers: int = 1, ray: str | None = None, env=None, policy=None
) -> Iterator[Episode]:
    """Episodes for ``indices``, in order, computed by ``workers`` processes, or by Ray
    actors on the instance ``ray`` names (``RayEpisodes``). In-process (one worker), ``env``
    and ``policy`` may be given instead of built from ``spec`` (every episode starts from
    ``reset(seed=...)`` and ``policy.reset(rng, ...)``, so the episodes are the same)."""
    if ray is not None:
        source = RayEpisodes(spec, ray, actors=None if workers <= 1 else workers)
        try:
            yield from source.episodes(indices)
        finally:
            source.close()
        return
    if workers <= 1 or len(indices) <= 1:
        w = _Worker(spec, env, policy)
        try:
            for i in indices:
                yield w.episode(i)
        finally:
            w.close()
        return
    ctx = mp.get_context("spawn")
    pool = ctx.Pool(min(workers, len(indices)), initializer=_init_worker, initargs=(spec,))
    try:
        yield from pool.imap(_work, indices, chunksize=1)
        pool.close()
    finally:
        pool.terminate()
        pool.join()


@dataclass
class CollectResult:
    """Summary of a collection run."""

    path: str
    episodes: int
    steps: int
    seconds: float
    first_episode: int
    total_episodes: int
    seed: int

    @property
    def steps_per_second(self) -> float:
        return self.steps / self.seconds if self.seconds > 0 else float("nan")

    def as_dict(self) -> dict[str, Any]:
        return {
            "file": self.path,
            "episodes": self.episodes,
            "steps": self.steps,
            "seconds": round(self.seconds, 3),
            "steps_per_s": round(self.steps_per_second, 1),
            "first_episode": self.first_episode,
            "total_episodes": self.total_episodes,
            "seed": self.seed,
        }


def collect(
    writer: DatasetWriter,
    spec: CollectSpec,
    episodes: int,
    workers: int = 1,
    on_episode: Callable[[int, Episode], None] | None = None,
    ray: str | None = None,
    env=None,
    policy=None,
) -> CollectResult:
    """Collect ``episodes`` new episodes into ``writer``; each is committed as it arrives
    (by this process alone, Ray's workers included: see ``generate_episodes``).

    Episode indices continue the dataset's numbering, so appending with the same base seed
    adds new episodes rather than repeating old ones. ``env``, ``policy``: built already
    (one worker; see ``generate_episodes``).
    """
    first = writer.num_episodes
    start = time.perf_counter()
    steps = 0
    for ep in generate_episodes(spec, range(first, first + episodes), workers, ray, env, policy):
        i = writer.add(ep)
        steps += ep.num_steps
        if on_episode is not None:
            on_episode(i, ep)
    return CollectResult(
        path=str(writer.path),
        episodes=episodes,
        steps=steps,
        seconds=time.perf_counter() - start,
        first_episode=first,
        total_episodes=writer.num_episodes,
        seed=spec.seed,
    )
