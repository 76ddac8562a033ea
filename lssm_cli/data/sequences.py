"""Normalised episodes as model inputs, and training windows (section 3.5.1).

Observations are split by the robot config into state streams (the model's x) and goal
streams (g, given to reward head and policy). Windows are sliding windows of a length drawn
per batch from [min_len, max_len] (thesis: 40-80 steps), clipped to the episodes available.
"""

from __future__ import annotations

import hashlib
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from lssm_cli.config.normalise import Normaliser
from lssm_cli.config.robot import RobotConfig
from lssm_cli.data.batch import Batch
from lssm_cli.data.multirate import assemble
from lssm_cli.data.store import DatasetHeader, DatasetReader, Episode
from lssm_cli.errors import DatasetError, NonFiniteDataError, UsageError

BAD_SAMPLE_CHOICES = ("error", "drop")


def step_observations(robot: RobotConfig, ep: Episode) -> dict[str, np.ndarray]:
    """The episode's per-step observations of ``robot``'s streams, (T+1, *obs_shape) each:
    as recorded, or stacked from its native-rate measurements when the per-step ones are
    missing (a log of raw sensor data, or a config that reads a stream differently)."""
    out, missing = {}, []
    for s in robot.streams:
        v = ep.observations.get(s.name)
        if v is not None and np.shape(v)[1:] == robot.obs_shape(s):
            out[s.name] = v
        else:
            missing.append(s.name)
    if missing:
        if ep.step_times is None or any(m not in ep.measurements for m in missing):
            raise DatasetError(f"episode {ep.id}: no observations of stream(s) {', '.join(missing)} shaped "
                               f"as the robot config says, and no measurements to stack them from")
        out.update(assemble(robot, ep.measurements, ep.step_times, streams=missing))
    return out


def dataset_fingerprint(header: DatasetHeader, first: Episode | None) -> str:
    """What tells one dataset from another whatever its path (a copy has the same, and an
    append keeps it): env, creation time and a hash of the first episode's actions."""
    digest = hashlib.sha256(np.ascontiguousarray(first.actions).tobytes()).hexdigest()[:16] if first is not None else "-"
    return f"{header.env_id}|{header.created_at}|{digest}"


@dataclass
class Source:
    """A dataset file episodes were read from: its path (resolved), fingerprint
    (``dataset_fingerprint``) and how many episodes it gave."""

    path: str
    fingerprint: str
    episodes: int


@dataclass
class Sequences:
    """Normalised episodes: per episode x (T+1, obs_dim), u (T, act_dim), r (T,),
    g (T+1, goal_dim); ``ids`` numbers them in their datasets (0, 1, ... unless a subset;
    on through the files in ``sources`` order); ``raw``, when kept, the recorded episodes
    themselves, indexed by those ids (goal relabelling recomputes rewards from them);
    ``sources`` the files read (``from_datasets``), None for episodes from elsewhere;
    ``dropped``, the episodes left out for holding NaN or infinite values
    (``from_datasets(on_bad_sample="drop")``; ids then count the episodes kept)."""

    robot: RobotConfig
    x: list[np.ndarray]
    u: list[np.ndarray]
    r: list[np.ndarray]
    g: list[np.ndarray]
    ids: list[int] | None = None
    raw: list[Episode] | None = None
    sources: list[Source] | None = None
    dropped: int = 0

    def __post_init__(self) -> None:
        if self.ids is None:
            self.ids = list(range(len(self.u)))

    def ids_by_source(self) -> list[tuple[Source, list[int]]]:
        """The episodes held, as each source file's own episode numbers (in the file)."""
        out, first = [], 0
        for src in self.sources or []:
            out.append((src, [i - first for i in self.ids if first <= i < first + src.episodes]))
            first += src.episodes
        return out

    @property
    def obs_dim(self) -> int:
        return sum(self.robot.step_feature_dim(s) for s in self.robot.streams if not s.goal)

    @property
    def act_dim(self) -> int:
        return self.robot.action_dim

    @property
    def goal_dim(self) -> int:
        return sum(self.robot.step_feature_dim(s) for s in self.robot.streams if s.goal)

    @property
    def stream_slices(self) -> dict[str, slice]:
        """Columns of x belonging to each state stream."""
        out, i = {}, 0
        for s in self.robot.streams:
            if not s.goal:
                out[s.name] = slice(i, i + self.robot.step_feature_dim(s))
                i += self.robot.step_feature_dim(s)
        return out

    def __len__(self) -> int:
        return len(self.u)

    @property
    def num_steps(self) -> int:
        return int(sum(len(u) for u in self.u))

    @classmethod
    def from_episodes(cls, robot: RobotConfig, episodes: Sequence[Episode]) -> "Sequences":
        """Normalise episodes by ``robot``'s streams: per-step observations where recorded,
        else stacked from native-rate measurements (``multirate.assemble``)."""
        norm = Normaliser(robot)
        has_goal = any(s.goal for s in robot.streams)
        xs, us, rs, gs = [], [], [], []
        for ep in episodes:
            obs = step_observations(robot, ep)
            xs.append(norm.flatten(obs, goal=False).astype(np.float32))
            n = len(ep.actions) + 1
            gs.append(norm.flatten(obs, goal=True).astype(np.float32) if has_goal else np.zeros((n, 0), np.float32))
            us.append(norm.normalise_action(ep.actions).astype(np.float32))
            rs.append(np.asarray(ep.rewards, dtype=np.float32))
        return cls(robot, xs, us, rs, gs)

    @classmethod
    def from_datasets(cls, paths: Sequence[str | Path], robot: RobotConfig | None = None, keep_raw: bool = False,
                      on_bad_sample: str = "error") -> "Sequences":
        """Read and normalise the episodes of one or more datasets of the same robot; with
        ``robot``, read them through that config instead (e.g. a subset of their streams,
        as the thesis learns the Mocap and LiDARVel drones from MocapVel's data);
        ``keep_raw`` keeps the recorded episodes too (``raw``). Episodes holding NaN or
        infinite values raise a ``NonFiniteDataError`` (``on_bad_sample="error"``) or are
        left out and counted in ``dropped`` (``"drop"``; the others are numbered 0, 1, ...)."""
        if on_bad_sample not in BAD_SAMPLE_CHOICES:
            raise UsageError(f"on_bad_sample must be one of {', '.join(BAD_SAMPLE_CHOICES)}, got {on_bad_sample!r}")
        if not paths:
            raise UsageError("no dataset given")
        through, episodes, sources, dropped = robot, [], [], 0
        parts: list[Sequences] = []
        for p in paths:
            with DatasetReader(p) as r:
                if robot is None:
                    robot = r.header.robot_config
                elif through is None and r.header.robot_config != robot:
                    raise UsageError(f"{p}: robot config differs from {paths[0]}; fit one robot at a time")
                mine = []
                for i in range(len(r)):
                    try:
                        mine.append(r.episode(i))
                    except NonFiniteDataError:
                        if on_bad_sample == "error":
                            raise
                        dropped += 1
                try:
                    parts.append(cls.from_episodes(robot, mine))
                except DatasetError as e:
                    via = f" (read through the robot config {robot.name!r} given)" if through is not None else ""
                    raise DatasetError(f"{p}: {e}{via}") from None
                episodes.extend(mine)
                sources.append(Source(str(Path(p).resolve()), dataset_fingerprint(r.header, mine[0] if mine else None), len(mine)))
        if not episodes:
            held = f" ({dropped} dropped for NaN or infinite values)" if dropped else ""
            raise DatasetError(f"{paths[0]}: dataset holds no episodes{held}")
        seqs = cls(robot, *([a for part in parts for a in getattr(part, k)] for k in ("x", "u", "r", "g")))
        seqs.raw = episodes if keep_raw else None
        seqs.sources = sources
        seqs.dropped = dropped
        return seqs

    def subset(self, idx: Sequence[int]) -> "Sequences":
        return Sequences(self.robot, [self.x[i] for i in idx], [self.u[i] for i in idx], [self.r[i] for i in idx],
                         [self.g[i] for i in idx], [self.ids[i] for i in idx], self.raw, self.sources)

    def extend_from(self, path: str | Path) -> int:
        """Append the episodes a dataset gained since these sequences were read from it (the
        learn-to-control loop's growing buffer, without rereading it); returns how many."""
        if self.dropped:
            raise UsageError("cannot extend sequences read with episodes dropped: their ids are renumbered")
        with DatasetReader(path) as r:  # read through self.robot (missing streams raise)
            first = self.ids[-1] + 1 if self.ids else 0
            episodes = [r.episode(i) for i in range(first, len(r))]
            new = Sequences.from_episodes(self.robot, episodes)
        for mine, theirs in ((self.x, new.x), (self.u, new.u), (self.r, new.r), (self.g, new.g)):
            mine.extend(theirs)
        if self.raw is not None:
            self.raw.extend(episodes)
        self.ids.extend(first + i for i in new.ids)
        if self.sources and self.sources[-1].path == str(Path(path).resolve()):
            self.sources[-1].episodes += len(new)  # the ids continue in the last file
        else:
            self.sources = None
        return len(new)

    def latest(self, max_steps: int) -> "Sequences":
        """The most recent episodes that together hold at most ``max_steps`` steps (at least
        one): a replay buffer of that capacity (Table A.4: 60,000)."""
        total, keep = 0, 0
        for u in reversed(self.u):
            if keep and total + len(u) > max_steps:
                break
            total, keep = total + len(u), keep + 1
        return self.subset(range(len(self) - keep, len(self)))

    def split(self, val_fraction: float, seed: int) -> tuple["Sequences", "Sequences"]:
        """Train/validation split by episode. Episode i is held out when a draw seeded by
        (seed, i) falls below ``val_fraction``, so an episode keeps its side when a dataset
        grows (``collect --append`` then ``fit-model --resume``); with none drawn, the
        episode with the smallest draw is held out (at least one each when n >= 2)."""
        n = len(self)
        if val_fraction <= 0 or n < 2:
            return self, self.subset([])
        draws = np.array([np.random.default_rng([seed, i]).random() for i in self.ids])
        val = draws < val_fraction
        if not val.any():
            val[int(np.argmin(draws))] = True
        if val.all():
            val[int(np.argmax(draws))] = False
        return self.subset(np.flatnonzero(~val).tolist()), self.subset(np.flatnonzero(val).tolist())

    def lengths(self) -> np.ndarray:
        """Every episode's steps, kept between calls while no episode is added (episodes are
        only appended, ``extend_from``): the per-step sampling need not walk every episode."""
        cached = getattr(self, "_lengths", None)
        if cached is None or len(cached) != len(self.u):
            cached = self._lengths = np.array([len(u) for u in self.u], dtype=np.int64)
        return cached

    def window_length(self, length: int) -> int:
        """``length`` clipped to the longest episode (in steps)."""
        return max(1, min(length, int(self.lengths().max())))

    def sample(self, rng: np.random.Generator, batch_size: int, length: int) -> Batch:
        """``batch_size`` random windows of ``length`` steps (x, u, r, g each ``length`` rows),
        episodes drawn in proportion to the windows they hold."""
        eps, starts, length = self.sample_spans(rng, batch_size, length)
        return self._stack(eps, starts, length)

    def sample_spans(self, rng: np.random.Generator, batch_size: int, length: int) -> tuple[np.ndarray, list[int], int]:
        """Where ``sample``'s windows lie: (episode positions, start steps, length)."""
        length = self.window_length(length)
        counts = np.maximum(self.lengths() - length + 1, 0).astype(float)
        probs = counts / counts.sum()
        eps = rng.choice(len(self.u), size=batch_size, p=probs)
        return eps, [int(rng.integers(0, counts[e])) for e in eps], length

    def windows(self, length: int, stride: int | None = None) -> Iterator[tuple[int, int]]:
        """(episode, start) of every window of ``length`` steps, in order."""
        stride = stride or length
        for e, u in enumerate(self.u):
            for s in range(0, len(u) - length + 1, stride):
                yield e, s

    def batch(self, spans: Sequence[tuple[int, int]], length: int) -> Batch:
        eps, starts = zip(*spans)
        return self._stack(eps, starts, length)

    def _stack(self, eps, starts, length: int) -> Batch:
        def cut(arrs):
            return torch.from_numpy(np.stack([arrs[e][s : s + length] for e, s in zip(eps, starts)]))

        u_prev = torch.from_numpy(np.stack([
            self.u[e][s - 1 : s - 1 + length] if s > 0 else np.concatenate([np.zeros_like(self.u[e][:1]), self.u[e][: length - 1]])
            for e, s in zip(eps, starts)
        ]))
        return Batch(x=cut(self.x), u=cut(self.u), r=cut(self.r), g=cut(self.g), u_prev=u_prev)


def split_record(train: Sequences, val: Sequences) -> dict[str, Any] | None:
    """A train/validation split (``Sequences.split``) as plain JSON for a checkpoint: per
    source file ``path``, ``fingerprint``, ``episodes`` and the file's episode numbers in
    ``train`` and ``val``; None when the episodes did not come from files."""
    if not train.sources:
        return None
    sides = zip(train.ids_by_source(), val.ids_by_source())
    return {"files": [{"path": src.path, "fingerprint": src.fingerprint, "episodes": src.episodes, "train": t, "val": v}
                      for (src, t), (_, v) in sides]}
