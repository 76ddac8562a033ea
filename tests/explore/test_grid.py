"""Layout parsing, the shipped thesis scenarios, and the sampled environment."""

from pathlib import Path

import numpy as np
import pytest

from lssm_cli.errors import UsageError
from lssm_cli.explore.grid import GridEnv, load_grid, parse_grid

GRIDS = Path(__file__).resolve().parents[2] / "examples" / "grids"
LEFT, RIGHT, UP, DOWN, STAY = range(5)


def test_every_shipped_layout_parses():
    names = {p.stem for p in GRIDS.glob("*.txt")}
    assert {"empty-room", "two-rooms", "four-rooms", "lava", "state-noise", "chain"} <= names
    assert {f"noisy-actions-{p}" for p in ("0.05", "0.1", "0.2")} <= names
    for p in GRIDS.glob("*.txt"):
        w = load_grid(p)
        assert w.num_states > 0 and 0 <= w.start < w.num_states
        np.testing.assert_allclose(w.transition_matrix().sum(-1), 1.0)


def test_chain_of_section_4_3_5():
    w = load_grid(GRIDS / "chain.txt")
    assert w.num_states == 5 and w.actions == ("left",) + ("right",) * 8
    assert w.start == 4 and w.deterministic and not w.has_lava
    assert w.successor[:, 0].tolist() == [0, 0, 1, 2, 3]  # left; stays at the left end
    for a in range(1, 9):
        assert w.successor[:, a].tolist() == [1, 2, 3, 4, 4]


def test_walls_block_and_states_are_row_major():
    w = parse_grid("#####\n#S.#.\n#...#\n")
    assert w.cells.tolist() == [[1, 1], [2, 1], [4, 1], [1, 2], [2, 2], [3, 2]]
    s = w.state_of(2, 1)
    assert w.successor[s, RIGHT] == s  # wall
    assert w.successor[s, DOWN] == w.state_of(2, 2)
    assert w.successor[s, UP] == s  # border wall
    lone = w.state_of(4, 1)
    assert w.successor[lone].tolist() == [lone] * 5  # walled in on every side (map edge is wall)
    with pytest.raises(UsageError):
        w.state_of(0, 0)


def test_action_noise_of_appendix_a33():
    w = load_grid(GRIDS / "noisy-actions-0.1.txt")
    np.testing.assert_allclose(w.noise[0], [0.2, 0.0, 0.1, 0.0, 0.0])
    p = w.transition_matrix()
    s = w.state_of(3, 3)
    up, down = w.state_of(3, 2), w.state_of(3, 4)
    assert p[s, UP, up] == pytest.approx(0.9 + 0.1 / 5)
    assert p[s, UP, down] == pytest.approx(0.1 / 5)
    assert p[s, DOWN, down] == 1.0
    assert not w.deterministic


def test_state_dependent_noise_rises_from_0_1_to_0_4():
    w = load_grid(GRIDS / "state-noise.txt")
    xs = sorted(set(w.cells[:, 0].tolist()))
    half = len(xs) // 2
    col_noise = [float(w.noise[w.cells[:, 0] == x].max()) for x in xs]
    assert col_noise[:half] == [0.0] * half
    np.testing.assert_allclose(col_noise[half:], [0.1, 0.2, 0.3, 0.4])
    assert np.all(w.noise == w.noise[:, :1])  # every action of a cell shares its noise


def test_lava_is_a_prison_with_an_unobserved_reset():
    w = load_grid(GRIDS / "lava.txt")
    lava = np.flatnonzero(w.lava)
    assert len(lava) == 4 and w.deterministic
    for s in lava:
        assert (w.successor[s] == s).all()
    env = GridEnv(w, np.random.default_rng(0), state=int(lava[0]))
    seen = set()
    for _ in range(200):
        env.state = int(lava[0])
        obs, reset = env.step(RIGHT)
        assert obs == lava[0] and reset and not w.lava[env.state]
        seen.add(env.state)
    assert len(seen) > 20  # uniformly random over the non-lava cells


def test_sampled_transitions_follow_the_transition_matrix_and_tries_restore_state():
    w = load_grid(GRIDS / "noisy-actions-0.2.txt")
    env = GridEnv(w, np.random.default_rng(1), state=w.state_of(3, 3))
    out = env.try_actions(20_000)
    assert env.state == w.state_of(3, 3)
    p = w.transition_matrix()[env.state]
    for a in range(5):
        freq = np.bincount(out[a], minlength=w.num_states) / out.shape[1]
        np.testing.assert_allclose(freq, p[a], atol=0.012)
    traj = env.try_sequences(np.array([[DOWN, DOWN], [RIGHT, STAY]]), 3)
    assert traj.shape == (2, 3, 3) and env.state == w.state_of(3, 3)
    assert (traj[0, :, 2] == w.state_of(3, 5)).all()


@pytest.mark.parametrize(
    "text, message",
    [
        ("#..#\n", "no start cell"),
        ("S.S\n", "second start"),
        ("S.x\n", "unknown map character 'x'"),
        ("colour: red\nS..\n", "unknown header 'colour'"),
        ("actions: left jump\nS..\n", "unknown action 'jump'"),
        ("action-noise: up=2\nS..\n", "not in [0, 1]"),
        ("actions: left right\naction-noise: up=0.1\nS..\n", "not in the action list"),
        ("noise: #=0.1\nS..\n", "legend key"),
        ("name: x\n", "no map"),
    ],
)
def test_layout_errors_name_the_problem(text, message):
    with pytest.raises(UsageError, match=message.replace("[", r"\[").replace("]", r"\]")):
        parse_grid(text, where="bad.txt")


def test_layout_error_locations_and_missing_file(tmp_path):
    with pytest.raises(UsageError, match=r"bad.txt:3:2"):
        parse_grid("; c\nS..\n.?.\n", where="bad.txt")
    with pytest.raises(UsageError, match="no such layout file"):
        load_grid(tmp_path / "none.txt")
