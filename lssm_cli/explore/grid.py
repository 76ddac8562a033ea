"""Discrete grid worlds of thesis section 4.3 and their text layout format.

A layout is a small text file (see ``examples/grids/README.md``)::

    ; comment
    name: lava
    actions: left right up down stay      (default; "right*8" repeats an action)
    action-noise: up=0.05 left=0.1        (per-action noise, appendix A.3.3)
    noise: a=0.1 b=0.2                    (legend: cells drawn 'a' have noise 0.1)
    #######
    #S....#
    #..L..#
    #######

Map characters: ``#`` (or a space) wall, ``.`` free cell, ``S`` the start (free), ``L`` lava
(a prison state: every action stays there), legend letters free cells with their own noise.
Everything outside the drawn map is wall. "Noise" ``p`` means: with probability ``p`` a
uniformly random entry of the action list is executed instead of the chosen one (section
4.3.3). A cell noise and an action noise combine as independent events,
``1 - (1 - p_cell) (1 - p_action)``.

States are the free cells (lava included) in row-major order, top row first; the observation
is the state itself (its ``(x, y)`` cell). Moving into a wall leaves the agent where it is.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from lssm_cli.config.loader import read_text
from lssm_cli.errors import UsageError

MOVES: dict[str, tuple[int, int]] = {
    "left": (-1, 0),
    "right": (1, 0),
    "up": (0, -1),
    "down": (0, 1),
    "stay": (0, 0),
}
"""Displacement ``(dx, dy)`` of each action name; ``y`` grows downwards (row index)."""

DEFAULT_ACTIONS = ("left", "right", "up", "down", "stay")

WALL, FREE, START, LAVA = "#", ".", "S", "L"
_HEADER = re.compile(r"^\s*([A-Za-z][A-Za-z_-]*)\s*:\s*(.*?)\s*$")
_KEYS = ("name", "actions", "action-noise", "noise", "description")


@dataclass(frozen=True, eq=False)
class GridWorld:
    """A parsed layout: states, actions and the true transition structure.

    Attributes:
        name: layout name (``name:`` header, else the file stem).
        width, height: map size in cells.
        free: (height, width) True where a cell is a state.
        cells: (S, 2) ``(x, y)`` of every state, in state order.
        lava: (S,) True for prison states.
        start: index of the start state.
        actions: action names, one per action index (repeats allowed, as in the chain).
        noise: (S, A) probability that a random action is executed instead of action a.
        successor: (S, A) the state action a leads to without noise (lava: itself).
        source: the layout text the world was parsed from.
        description: free text from the ``description:`` header.
    """

    name: str
    width: int
    height: int
    free: np.ndarray
    cells: np.ndarray
    lava: np.ndarray
    start: int
    actions: tuple[str, ...]
    noise: np.ndarray
    successor: np.ndarray
    source: str
    description: str = ""
    index: np.ndarray = field(repr=False, default=None)  # (height, width) state index or -1

    @property
    def num_states(self) -> int:
        return len(self.cells)

    @property
    def num_actions(self) -> int:
        return len(self.actions)

    @property
    def deterministic(self) -> bool:
        """True when no action anywhere is noisy (lava resets are not transitions)."""
        return not bool((self.noise > 0).any())

    @property
    def has_lava(self) -> bool:
        return bool(self.lava.any())

    def transition_matrix(self) -> np.ndarray:
        """True ``p(s' | s, a)``, shape (S, A, S)."""
        s_n, a_n = self.num_states, self.num_actions
        p = np.zeros((s_n, a_n, s_n))
        rows = np.arange(s_n)[:, None]
        cols = np.arange(a_n)[None, :]
        np.add.at(p, (rows, cols, self.successor), 1.0 - self.noise)
        for alt in range(a_n):  # a random action (each entry of the list equally likely)
            np.add.at(p, (rows, cols, self.successor[:, alt : alt + 1]), self.noise / a_n)
        return p

    def state_of(self, x: int, y: int) -> int:
        """State index of cell ``(x, y)``; ``UsageError`` for a wall."""
        if not (0 <= x < self.width and 0 <= y < self.height) or self.index[y, x] < 0:
            raise UsageError(f"cell ({x}, {y}) is not a free cell of layout {self.name!r}")
        return int(self.index[y, x])


def _parse_actions(value: str, where: str) -> tuple[str, ...]:
    out: list[str] = []
    for tok in value.split():
        name, _, rep = tok.partition("*")
        name = name.lower()
        if name not in MOVES:
            raise UsageError(f"{where}: unknown action {name!r} (known: {', '.join(MOVES)})")
        try:
            n = int(rep) if rep else 1
        except ValueError:
            raise UsageError(f"{where}: bad repeat count in {tok!r}") from None
        if n < 1:
            raise UsageError(f"{where}: repeat count must be at least 1 in {tok!r}")
        out += [name] * n
    if not out:
        raise UsageError(f"{where}: empty action list")
    return tuple(out)


def _parse_probabilities(value: str, where: str) -> dict[str, float]:
    out: dict[str, float] = {}
    for tok in value.split():
        key, sep, val = tok.partition("=")
        if not sep or not key:
            raise UsageError(f"{where}: expected KEY=PROBABILITY, got {tok!r}")
        try:
            p = float(val)
        except ValueError:
            raise UsageError(f"{where}: {val!r} is not a number") from None
        if not 0.0 <= p <= 1.0:
            raise UsageError(f"{where}: probability {p} is not in [0, 1]")
        out[key] = p
    return out


def parse_grid(text: str, name: str = "grid", where: str | None = None) -> GridWorld:
    """Parse a layout (format in the module doc). ``where`` names the source in errors."""
    where = where or name
    header: dict[str, tuple[str, int]] = {}
    rows: list[tuple[str, int]] = []
    for lineno, raw in enumerate(text.splitlines(), 1):
        line = raw.rstrip("\r\n")
        if line.lstrip().startswith(";"):
            continue
        m = _HEADER.match(line) if not rows else None
        if m:
            key = m.group(1).lower()
            if key not in _KEYS:
                raise UsageError(f"{where}:{lineno}: unknown header {key!r} (known: {', '.join(_KEYS)})")
            if key in header:
                raise UsageError(f"{where}:{lineno}: header {key!r} given twice")
            header[key] = (m.group(2), lineno)
            continue
        if not line.strip():
            if rows:
                rows.append(("", lineno))  # blank line inside the map: a row of walls
            continue
        rows.append((line, lineno))
    while rows and not rows[-1][0].strip():
        rows.pop()
    if not rows:
        raise UsageError(f"{where}: no map (draw the cells after the header lines)")

    actions = DEFAULT_ACTIONS
    if "actions" in header:
        actions = _parse_actions(header["actions"][0], f"{where}:{header['actions'][1]}")
    action_noise = np.zeros(len(actions))
    if "action-noise" in header:
        val, ln = header["action-noise"]
        for key, p in _parse_probabilities(val, f"{where}:{ln}").items():
            if key not in MOVES:
                raise UsageError(f"{where}:{ln}: unknown action {key!r} in action-noise")
            if key not in actions:
                raise UsageError(f"{where}:{ln}: action-noise names {key!r}, which is not in the action list")
            action_noise[[i for i, a in enumerate(actions) if a == key]] = p
    legend: dict[str, float] = {}
    if "noise" in header:
        val, ln = header["noise"]
        legend = _parse_probabilities(val, f"{where}:{ln}")
        for ch in legend:
            if len(ch) != 1 or ch in (WALL, FREE, START, LAVA, " ") or not ch.isprintable():
                raise UsageError(f"{where}:{ln}: legend key {ch!r} must be one character other than '# . S L'")

    height = len(rows)
    width = max(len(r) for r, _ in rows)
    index = np.full((height, width), -1, dtype=np.int64)
    cells, lava, cell_noise = [], [], []
    start = None
    for y, (row, lineno) in enumerate(rows):
        for x, ch in enumerate(row):
            if ch in (WALL, " "):
                continue
            if ch not in (FREE, START, LAVA) and ch not in legend:
                raise UsageError(
                    f"{where}:{lineno}:{x + 1}: unknown map character {ch!r} "
                    "(use # . S L or a letter from the 'noise:' legend)"
                )
            if ch == START:
                if start is not None:
                    raise UsageError(f"{where}:{lineno}:{x + 1}: a second start cell 'S'")
                start = len(cells)
            index[y, x] = len(cells)
            cells.append((x, y))
            lava.append(ch == LAVA)
            cell_noise.append(legend.get(ch, 0.0))
    if start is None:
        raise UsageError(f"{where}: no start cell 'S' in the map")
    cells_a = np.asarray(cells, dtype=np.int64)
    lava_a = np.asarray(lava, dtype=bool)
    if lava_a.all():
        raise UsageError(f"{where}: every free cell is lava")

    s_n, a_n = len(cells), len(actions)
    successor = np.empty((s_n, a_n), dtype=np.int64)
    for s, (x, y) in enumerate(cells):
        for a, act in enumerate(actions):
            if lava_a[s]:
                successor[s, a] = s
                continue
            dx, dy = MOVES[act]
            nx, ny = x + dx, y + dy
            inside = 0 <= nx < width and 0 <= ny < height and index[ny, nx] >= 0
            successor[s, a] = index[ny, nx] if inside else s
    noise = 1.0 - (1.0 - np.asarray(cell_noise)[:, None]) * (1.0 - action_noise[None, :])
    noise[lava_a] = 0.0
    free = index >= 0
    for a in (index, cells_a, lava_a, noise, successor, free):
        a.setflags(write=False)
    return GridWorld(
        name=header.get("name", (name, 0))[0] or name,
        width=width,
        height=height,
        free=free,
        cells=cells_a,
        lava=lava_a,
        start=int(start),
        actions=actions,
        noise=noise,
        successor=successor,
        source=text,
        description=header.get("description", ("", 0))[0],
        index=index,
    )


def load_grid(path: str | Path) -> GridWorld:
    """Read and parse a layout file; ``UsageError`` when it is missing or malformed."""
    path = Path(path)
    if not path.exists():
        raise UsageError(f"{path}: no such layout file")
    if path.is_dir():
        raise UsageError(f"{path}: is a directory, not a layout file")
    text = read_text(path, what="layout file")  # refuses a FIFO (without blocking), a device, binary
    return parse_grid(text, name=path.stem, where=str(path))


class GridEnv:
    """The real environment: samples transitions of a ``GridWorld`` with its own RNG.

    Prison states: a step taken in a lava cell is observed as lava -> lava, after which the
    agent is put on a uniformly random non-lava cell (the reset is not a transition the
    agent observes, section 4.3.2).
    """

    def __init__(self, world: GridWorld, rng: np.random.Generator, state: int | None = None):
        self.world = world
        self.rng = rng
        self.state = world.start if state is None else int(state)
        self._noisy = world.noise > 0
        self._safe = np.flatnonzero(~world.lava)

    def sample(self, states: np.ndarray, actions: np.ndarray) -> np.ndarray:
        """Next states for arrays of (state, action) pairs (broadcast); draws random numbers
        only for pairs that are noisy."""
        w = self.world
        states, actions = np.broadcast_arrays(np.asarray(states), np.asarray(actions))
        out = w.successor[states, actions]
        noisy = self._noisy[states, actions]
        if noisy.any():
            idx = np.flatnonzero(noisy)
            u = self.rng.random(idx.size)
            alt = self.rng.integers(w.num_actions, size=idx.size)
            flip = u < w.noise[states.flat[idx], actions.flat[idx]]
            flat = out.reshape(-1).copy()
            flat[idx[flip]] = w.successor[states.flat[idx[flip]], alt[flip]]
            out = flat.reshape(states.shape)
        return out

    def try_actions(self, samples: int) -> np.ndarray:
        """Outcomes (A, samples) of trying every action from the current state; the
        environment state is left as it was (Algorithm 2's ``env.set_state(s)``)."""
        a_n = self.world.num_actions
        acts = np.repeat(np.arange(a_n)[:, None], samples, axis=1)
        return self.sample(np.full_like(acts, self.state), acts)

    def try_sequences(self, sequences: np.ndarray, samples: int) -> np.ndarray:
        """State trajectories (K, samples, T+1) of trying each action sequence (K, T) from the
        current state; lava holds the agent (no reset inside a try-out). State restored."""
        k, t_n = sequences.shape
        traj = np.empty((k, samples, t_n + 1), dtype=np.int64)
        traj[:, :, 0] = self.state
        for t in range(t_n):
            traj[:, :, t + 1] = self.sample(traj[:, :, t], np.repeat(sequences[:, t : t + 1], samples, axis=1))
        return traj

    def step(self, action: int) -> tuple[int, bool]:
        """Execute ``action``; returns the observed next state and whether the agent was then
        reset out of a prison state (``self.state`` is where it continues from)."""
        s = self.state
        s2 = int(self.sample(np.asarray([s]), np.asarray([action]))[0])
        if self.world.lava[s]:
            self.state = int(self.rng.choice(self._safe))
            return s2, True
        self.state = s2
        return s2, False
