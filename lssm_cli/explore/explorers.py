"""Exploration criteria of section 4.3: empowerment gain (Algorithm 2, eq. 4.12), its
action-sequence variant (appendix A.3.4, eq. A.3), information gain, novelty and surprise.

Every explorer scores candidates (single actions, or action sequences for the A.3.4
variant) in the current state and picks the highest score; ties go to the first candidate
(exact comparison, except that empowerment gains within ``EG_TIE_TOL`` of the best tie: see
``first_best``). Scores are natural-log quantities where they are
information measures. The readings chosen where the thesis is ambiguous are listed in
``docs/explore.md``.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass

import numpy as np

from lssm_cli.explore.empowerment import BA_MAX_ITER, BA_TOL, candidate_empowerment
from lssm_cli.explore.grid import GridEnv, GridWorld
from lssm_cli.explore.model import DirichletModel, expected_information_gain

CRITERIA = ("eg", "ig", "novelty", "surprise")
"""Names accepted by ``make_explorer``."""

_CHUNK_FLOATS = 4_000_000  # channel elements built and solved at once (about 32 MB)

EG_TIE_TOL = 1e-12
"""Empowerment gains (nats) this close to the best tie with it. Blahut-Arimoto's compiled and
numpy loops agree to about 1e-14 nats but not in the last bits, so gains that are equal in
exact arithmetic (candidates equal by a symmetry of the map) would otherwise be ordered by
rounding; 1e-12 is a million times below the stopping rule's 1e-6."""


def first_best(scores: np.ndarray, tol: float = 0.0) -> int:
    """Index of the first score within ``tol`` of the largest (``np.argmax`` for tol = 0)."""
    scores = np.asarray(scores)
    if tol <= 0:
        return int(np.argmax(scores))
    return int(np.argmax(scores >= scores.max() - tol))


@dataclass
class Decision:
    """What an explorer chose in one state.

    Attributes:
        plan: actions to execute, first one next (one action; T for action sequences).
        scores: (K,) score of every candidate of ``Explorer.candidates``.
        choice: index of the chosen candidate.
    """

    plan: list[int]
    scores: np.ndarray
    choice: int


class Explorer:
    """Base class: an explorer scores candidates from the current state of ``env``.

    Args:
        world: the layout (for sizes).
        env: the real environment; explorers that try actions do so from ``env.state`` and
            leave it unchanged.
        model: the shared forward model, updated by the run loop after every real step.
        visits: (S,) visit counts, maintained by the run loop.
        samples: outcomes drawn per tried action (1 in deterministic worlds, 10 otherwise).
    """

    name = "base"
    tie_tol = 0.0  # scores this close to the best tie with it (``first_best``)

    def __init__(self, world: GridWorld, env: GridEnv, model: DirichletModel, visits: np.ndarray, samples: int):
        self.world, self.env, self.model, self.visits, self.samples = world, env, model, visits, int(samples)
        self.candidates = np.arange(world.num_actions)[:, None]  # (K, L) action sequences

    def decide(self, s: int) -> Decision:
        scores = self.scores(s)
        choice = first_best(scores, self.tie_tol)
        return Decision(plan=[int(a) for a in self.candidates[choice]], scores=scores, choice=choice)

    def scores(self, s: int) -> np.ndarray:
        raise NotImplementedError

    def observed(self, s: int, a: int, s2: int) -> None:
        """Called after the model was updated with the real transition ``s --a--> s2``."""

    # resumable state beyond model, visits and RNG (empty for stateless explorers)
    def state_arrays(self) -> dict[str, np.ndarray]:
        return {}

    def load_state_arrays(self, arrays: dict[str, np.ndarray]) -> None:
        pass


class InformationGain(Explorer):
    """Expected information gain of one more observation of (s, a) about the forward model:
    closed-form KL between Dirichlet posteriors in expectation over the predictive."""

    name = "ig"

    def scores(self, s: int) -> np.ndarray:
        return expected_information_gain(self.model.counts[s], self.model.alpha)


class Novelty(Explorer):
    """Novelty seeking: minus the visit count of the state each action leads to (the mean
    over the sampled outcomes), so the least-visited reachable next state scores highest."""

    name = "novelty"

    def scores(self, s: int) -> np.ndarray:
        out = self.env.try_actions(self.samples)  # (A, n)
        return -self.visits[out].sum(1) / out.shape[1]


class Surprise(Explorer):
    """Surprise: the prediction error ``-ln p(s' | s, a)`` of the forward model (eq. 4.2 in
    log form) for the outcome of trying each action, averaged over the sampled outcomes."""

    name = "surprise"

    def scores(self, s: int) -> np.ndarray:
        out = self.env.try_actions(self.samples)  # (A, n)
        p = self.model.predictive[s, np.arange(out.shape[0])[:, None], out]
        return -np.log(p).sum(1) / out.shape[1]


def equivalent_candidates(counts: np.ndarray, s: int, acts: np.ndarray, nxt: np.ndarray, horizon: int):
    """Group candidate updates (s, acts[k], nxt[k]) whose empowerment is equal by symmetry.

    Two candidates with the same outcome are equivalent when relabelling their two actions
    turns one updated model into the other: with T = 1 it suffices that the actions have
    identical counts in s (the channel is the set of rows of s), with T > 1 they must have
    identical counts in every state. Their T-step channels are then row permutations of
    each other, so one Blahut-Arimoto solve serves both and their tie is exact.

    Returns:
        rep: indices of one candidate per group; inv: (K,) group of each candidate.
    """
    slices = counts[s] if horizon == 1 else counts.transpose(1, 0, 2)  # (A, S) or (A, S, S) views
    rep: list[int] = []
    inv = np.empty(len(acts), dtype=np.int64)
    for k, (a, b) in enumerate(zip(acts.tolist(), nxt.tolist())):
        g = next((g for g, r in enumerate(rep) if nxt[r] == b and np.array_equal(slices[acts[r]], slices[a])), len(rep))
        if g == len(rep):
            rep.append(k)
        inv[k] = g
    return np.asarray(rep, dtype=np.int64), inv


class EmpowermentGain(Explorer):
    """Empowerment gain, Algorithm 2: for each action, the mean over its sampled outcomes s'
    of E^T(s) under the model updated with (s, a, s'), minus E^T(s) under the current model.

    All candidate models (one per distinct (a, s')) and, when needed, the current model are
    solved in one Blahut-Arimoto batch. E^T(s) of the current model is cached where it is
    exactly known: after the real step (s, a, s') the model *is* the candidate model of
    (a, s'), so its E^T(s) is reused; with T = 1 the channel of a state depends only on that
    state's rows, so cached values of other states stay valid across updates.

    ``warm_start`` (off by default, not part of the thesis's procedure) starts Blahut-Arimoto
    for E^T(s) from the last source distribution found in s and for the candidates from the
    current model's; it needs far fewer iterations but its values differ from the
    uniform-start ones by up to the error the stopping rule leaves.
    """

    name = "eg"
    tie_tol = EG_TIE_TOL

    def __init__(
        self, world, env, model, visits, samples, horizon: int = 1, tol: float = BA_TOL,
        max_iter: int = BA_MAX_ITER, warm_start: bool = False,
    ):
        super().__init__(world, env, model, visits, samples)
        self.horizon, self.tol, self.max_iter, self.warm_start = int(horizon), tol, max_iter, bool(warm_start)
        self._cache = np.full(world.num_states, np.nan)
        n_seq = world.num_actions ** self.horizon
        self._source = np.full((world.num_states, n_seq), np.nan) if self.warm_start else None
        self._pending: tuple[int, dict[tuple[int, int], tuple[float, int]], np.ndarray | None] | None = None

    def current_empowerment(self, s: int) -> float:
        """E^T(s) of the current model (cached where exact)."""
        if np.isnan(self._cache[s]):
            res = candidate_empowerment(self.model.predictive, s, self.horizon, tol=self.tol, max_iter=self.max_iter,
                                        init=self._init(s))
            self._cache[s] = res.capacity[0]
            if self._source is not None:
                self._source[s] = res.source[0]
        return float(self._cache[s])

    def _init(self, s: int):
        if self._source is None or np.isnan(self._source[s, 0]):
            return None
        return self._source[s]

    def scores(self, s: int) -> np.ndarray:
        a_n, s_n = self.world.num_actions, self.world.num_states
        out = self.env.try_actions(self.samples)  # (A, n)
        if out.shape[1] == 1:  # what np.unique gives for one outcome per action
            keys, weights = np.arange(a_n) * s_n + out[:, 0], np.ones(a_n, dtype=np.int64)
        else:
            keys, weights = np.unique(np.arange(a_n)[:, None] * s_n + out, return_counts=True)
        acts, nxt = keys // s_n, keys % s_n
        rep, inv = equivalent_candidates(self.model.counts, s, acts, nxt, self.horizon)
        new_rows = self.model.updated_rows(s, acts[rep], nxt[rep])[:, None, :]  # (K', 1, S)
        rows = np.stack([np.full(len(rep), s), acts[rep]], axis=-1)[:, None, :]
        with_old = np.isnan(self._cache[s]) and not self.warm_start
        if with_old:  # the current model joins the batch as a candidate without changes
            rows = np.concatenate([np.full((1, 1, 2), -1), rows])
            new_rows = np.concatenate([np.zeros((1, 1, s_n)), new_rows])
        pred, t_n, tol, its = self.model.predictive, self.horizon, self.tol, self.max_iter
        if with_old:
            res = candidate_empowerment(pred, s, t_n, rows, new_rows, tol, its)
            self._cache[s] = res.capacity[0]
            e_new, src = res.capacity[1:], None
        else:
            self.current_empowerment(s)  # first: warm-started candidates start from its source
            res = candidate_empowerment(pred, s, t_n, rows, new_rows, tol, its, init=self._init(s))
            e_new, src = res.capacity, res.source if self.warm_start else None
        e_old = float(self._cache[s])
        gain = np.zeros(a_n)
        np.add.at(gain, acts, weights / out.shape[1] * e_new[inv])
        self._pending = (s, {(int(a), int(b)): (float(e_new[i]), int(i)) for a, b, i in zip(acts, nxt, inv)}, src)
        return gain - e_old

    def observed(self, s: int, a: int, s2: int) -> None:
        if self.horizon == 1:
            self._cache[s] = np.nan
        else:
            self._cache[:] = np.nan
        pending, self._pending = self._pending, None
        if pending is not None and pending[0] == s and (a, s2) in pending[1]:
            value, i = pending[1][(a, s2)]
            self._cache[s] = value
            if pending[2] is not None:
                self._source[s] = pending[2][i]

    def state_arrays(self) -> dict[str, np.ndarray]:
        out = {"empowerment_cache": self._cache.copy()}
        if self._source is not None:
            out["source_cache"] = self._source.copy()
        return out

    def load_state_arrays(self, arrays: dict[str, np.ndarray]) -> None:
        if "empowerment_cache" in arrays:
            self._cache[:] = arrays["empowerment_cache"]
        if self._source is not None and "source_cache" in arrays:
            self._source[:] = arrays["source_cache"]


class SequenceEmpowermentGain(Explorer):
    """The alternative empowerment gain of appendix A.3.4 (eq. A.3): every action sequence
    a_{1:T} is tried in the real environment (``samples`` rollouts, state restored), the
    model updated with all T transitions of a rollout, and the gain is the mean over
    rollouts of E^T(s_1) after minus before. The best sequence is then executed as a whole.
    Costs A^T candidate models per decision (thesis: "exponentially more expensive")."""

    name = "eg-sequences"
    tie_tol = EG_TIE_TOL

    def __init__(
        self, world, env, model, visits, samples, horizon: int = 2, tol: float = BA_TOL,
        max_iter: int = BA_MAX_ITER, warm_start: bool = False,
    ):
        super().__init__(world, env, model, visits, samples)
        self.horizon, self.tol, self.max_iter, self.warm_start = int(horizon), tol, max_iter, bool(warm_start)
        self.candidates = np.array(list(itertools.product(range(world.num_actions), repeat=self.horizon)), dtype=np.int64)

    def scores(self, s: int) -> np.ndarray:
        s_n, a_n, t_n = self.world.num_states, self.world.num_actions, self.horizon
        k_n = len(self.candidates)
        traj = self.env.try_sequences(self.candidates, self.samples)  # (K, n, T+1)
        old = candidate_empowerment(self.model.predictive, s, t_n, tol=self.tol, max_iter=self.max_iter)
        e_old, init = float(old.capacity[0]), old.source[0] if self.warm_start else None
        flat = np.concatenate([np.repeat(np.arange(k_n), self.samples)[:, None], traj.reshape(-1, t_n + 1)], axis=1)
        uniq, weights = np.unique(flat, axis=0, return_counts=True)  # distinct (sequence, rollout)
        seq_of = uniq[:, 0]
        st, nt = uniq[:, 1:-1], uniq[:, 2:]  # (D, T) states and next states
        at = self.candidates[seq_of]  # (D, T)
        pair = st * a_n + at
        same = pair[:, :, None] == pair[:, None, :]  # (D, T, T)
        dup = np.triu(same, k=1).any(axis=1)  # a later repeat of an earlier (s, a) of the rollout
        inc = np.einsum("dji,dis->djs", same.astype(np.float64), np.eye(s_n)[nt])  # (D, T, S)
        cnt = self.model.counts[st, at] + inc.astype(np.int64)
        new_rows = self.model.rows(cnt, cnt.sum(-1))
        rows = np.stack([st, at], axis=-1)
        rows[dup] = -1
        e_new = np.empty(len(uniq))
        chunk = max(1, _CHUNK_FLOATS // (a_n**t_n * s_n))
        for i in range(0, len(uniq), chunk):
            sl = slice(i, i + chunk)
            e_new[sl] = candidate_empowerment(self.model.predictive, s, t_n, rows[sl], new_rows[sl], self.tol,
                                              self.max_iter, init=init).capacity
        gain = np.zeros(k_n)
        np.add.at(gain, seq_of, weights / self.samples * e_new)
        return gain - e_old


def make_explorer(
    criterion: str,
    world: GridWorld,
    env: GridEnv,
    model: DirichletModel,
    visits: np.ndarray,
    samples: int,
    horizon: int = 1,
    sequences: bool = False,
    tol: float = BA_TOL,
    max_iter: int = BA_MAX_ITER,
    warm_start: bool = False,
) -> Explorer:
    """The explorer named ``criterion`` (one of ``CRITERIA``); ``sequences`` selects the
    A.3.4 variant of empowerment gain, ``warm_start`` its opt-in Blahut-Arimoto warm start."""
    if criterion == "eg":
        cls = SequenceEmpowermentGain if sequences else EmpowermentGain
        return cls(world, env, model, visits, samples, horizon=horizon, tol=tol, max_iter=max_iter, warm_start=warm_start)
    simple = {"ig": InformationGain, "novelty": Novelty, "surprise": Surprise}
    if criterion not in simple:
        raise ValueError(f"unknown criterion {criterion!r}")
    return simple[criterion](world, env, model, visits, samples)
