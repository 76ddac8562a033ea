"""Exploration behaviour of thesis chapter 4: the chain (table 4.1), rooms, lava, noise.

Default tests use short runs; the thesis-length runs are marked slow. Figures measured
with these seeds are listed in docs/explore.md.
"""

from pathlib import Path

import numpy as np
import pytest

from lssm_cli.explore.empowerment import blahut_arimoto, empowerment, t_step_channels
from lssm_cli.explore.explorers import EG_TIE_TOL
from lssm_cli.explore.grid import load_grid, parse_grid
from lssm_cli.explore.model import expected_information_gain
from lssm_cli.explore.run import ExplorationRun, ExploreConfig, lava_visit_ratio

GRIDS = Path(__file__).resolve().parents[2] / "examples" / "grids"
TABLE_4_1_IG = [4, 18, 138, 1095, 8745]
ROOM5 = "#######\n#S....#\n#.....#\n#.....#\n#.....#\n#.....#\n#######\n"


def explore(layout, criterion, steps, horizon=1, seed=0, **kw):
    world = load_grid(GRIDS / f"{layout}.txt") if "\n" not in layout else parse_grid(layout)
    run = ExplorationRun(world, ExploreConfig(criterion=criterion, horizon=horizon, steps=steps, seed=seed, **kw))
    run.advance()
    return world, run


def border_mask(world):
    x, y = world.cells[:, 0], world.cells[:, 1]
    return (x == x.min()) | (x == x.max()) | (y == y.min()) | (y == y.max())


# -- the chain of section 4.3.5 ---------------------------------------------------------


def test_chain_novelty_visits_every_state_2000_times():
    _, run = explore("chain", "novelty", 10_000)
    assert run.visit_counts().tolist() == [2000] * 5


def test_chain_information_gain_is_skewed_to_the_right_end_like_table_4_1():
    _, run = explore("chain", "ig", 10_000)
    v = run.visit_counts()
    assert np.all(np.diff(v) > 0) and v[-1] > 0.85 * v.sum()
    assert np.abs(v - TABLE_4_1_IG).max() <= 5, v  # measured: 3, 18, 138, 1094, 8747
    right = run.action_counts()[1:]
    assert right.min() > 0.9 * right.max()  # IG spreads over all 8 right actions


def test_chain_surprise_piles_up_at_the_right_end():
    _, run = explore("chain", "surprise", 10_000)
    v = run.visit_counts()
    assert np.all(np.diff(v) > 0) and v[-1] > 0.8 * v.sum()


def _check_chain_eg(run, ig_right_end):
    v, acts = run.visit_counts(), run.action_counts()
    n = v.sum()
    assert v.min() >= 0.15 * n  # explores every state
    right = acts[1:]
    assert right.max() >= 0.99 * right.sum()  # one of the 8 right actions, not spread over them
    assert v[-1] < 0.3 * n < ig_right_end  # no pile-up at the right end


def test_chain_empowerment_gain_short():
    _, run = explore("chain", "eg", 2000)
    _check_chain_eg(run, ig_right_end=0.85 * 2000)


@pytest.mark.slow
def test_chain_empowerment_gain_10000_steps():
    _, ig = explore("chain", "ig", 10_000)
    _, run = explore("chain", "eg", 10_000)
    _check_chain_eg(run, ig_right_end=ig.visit_counts()[-1])
    assert run.visit_counts().tolist() == [2000] * 5  # measured; thesis: 1538, 2307, 2308, 2308, 1539


# -- deterministic rooms (section 4.3.1) --------------------------------------------------


def test_room_eg_prefers_the_interior_and_novelty_is_uniform():
    world, run = explore(ROOM5, "eg", 2500)
    v, border = run.visit_counts(), border_mask(world)
    assert v.min() > 0 and v[~border].mean() > 1.2 * v[border].mean()
    _, nov = explore(ROOM5, "novelty", 2500)
    assert nov.visit_counts().max() - nov.visit_counts().min() <= 2


@pytest.mark.slow
def test_empty_room_50000_steps():
    world, run = explore("empty-room", "eg", 50_000)
    v, border = run.visit_counts(), border_mask(world)
    assert v.min() > 0.5 * v.mean() and v[~border].mean() > 1.2 * v[border].mean()
    # visits follow the empowerment landscape: 5 reachable cells inside, 4 on an edge, 3 in a corner
    x, y = world.cells[:, 0], world.cells[:, 1]
    corner = (x == 1) & (y == 1)
    assert v[corner][0] < v[border & ~corner].mean() < v[~border].mean()
    _, nov = explore("empty-room", "novelty", 50_000)
    assert nov.visit_counts().max() - nov.visit_counts().min() <= 2


# -- the scores are what the thesis defines ------------------------------------------------


def test_eg_score_is_new_minus_old_empowerment_of_the_current_state():
    world = load_grid(GRIDS / "noisy-actions-0.2.txt")
    run = ExplorationRun(world, ExploreConfig(criterion="eg", horizon=2, steps=30, seed=1))
    run.advance()
    s = run.env.state
    rng_state = run.rng.bit_generator.state
    scores = run.explorer.scores(s)
    run.rng.bit_generator.state = rng_state
    out = run.env.try_actions(10)  # the same samples the explorer drew
    p = run.model.predictive
    e_old = empowerment(p, s, 2)
    for a in range(world.num_actions):
        gains = []
        for s2 in out[a]:
            m = run.model.copy()
            m.update(s, a, int(s2))
            gains.append(empowerment(m.predictive, s, 2) - e_old)
        assert scores[a] == pytest.approx(np.mean(gains), abs=1e-12)


def test_sequence_eg_score_updates_the_model_with_the_whole_rollout():
    world = parse_grid("#####\n#S..#\n#...#\n#####\n")
    run = ExplorationRun(world, ExploreConfig(criterion="eg", horizon=2, steps=6, seed=0, sequences=True))
    run.advance()
    s = run.env.state
    scores = run.explorer.scores(s)
    e_old = empowerment(run.model.predictive, s, 2)
    for k, (a1, a2) in enumerate(run.explorer.candidates):
        m = run.model.copy()
        s1 = int(world.successor[s, a1])
        m.update(s, a1, s1)
        m.update(s1, a2, int(world.successor[s1, a2]))
        assert scores[k] == pytest.approx(empowerment(m.predictive, s, 2) - e_old, abs=1e-12)
    assert run.t == 6 and run.decisions == 3  # whole sequences are executed


def test_ig_novelty_surprise_scores():
    world = load_grid(GRIDS / "chain.txt")
    _, run = explore("chain", "ig", 40)
    s = run.env.state
    np.testing.assert_array_equal(run.explorer.scores(s), expected_information_gain(run.model.counts[s], 0.01))
    for crit in ("novelty", "surprise"):
        _, r = explore("chain", crit, 40)
        s = r.env.state
        nxt = world.successor[s]
        want = -r.visits[nxt] if crit == "novelty" else -np.log(r.model.predictive[s, np.arange(9), nxt])
        np.testing.assert_array_equal(r.explorer.scores(s), want)


def test_ties_go_to_the_first_action():
    # in a fresh state every criterion sees equal scores for the 8 right actions (and IG,
    # surprise and EG for all 9): the first one wins, exactly (EG: within EG_TIE_TOL)
    for crit in ("ig", "surprise", "eg", "novelty"):
        _, run = explore("chain", crit, 1)
        tol = EG_TIE_TOL if crit == "eg" else 0.0
        best = run.scores[0].max()
        assert run.choices[0] == int(np.flatnonzero(run.scores[0] >= best - tol)[0])
    _, run = explore("chain", "eg", 1)
    assert len(set(run.scores[0][1:].tolist())) == 1  # the 8 right candidates tie exactly
    # left (to s4) and right (stay in s5) are equal by the chain's symmetry, up to rounding
    assert abs(run.scores[0][0] - run.scores[0][1]) < 1e-15 and run.choices[0] == 0


def test_batched_channels_and_blahut_arimoto_match_one_model_at_a_time():
    world, run = explore("lava", "eg", 200, horizon=3)
    s = run.env.state
    p = run.model.predictive
    acts = np.arange(world.num_actions)
    nxt = world.successor[s]
    new = run.model.updated_rows(s, acts, nxt)
    rows = np.stack([np.full(5, s), acts], -1)[:, None, :]
    batch = blahut_arimoto(t_step_channels(p, s, 3, rows, new[:, None])).capacity
    for a in acts:
        m = run.model.copy()
        m.update(s, a, int(nxt[a]))
        assert batch[a] == empowerment(m.predictive, s, 3)  # bit-identical


# -- prison states (section 4.3.2, figure 4.2f) ------------------------------------------


@pytest.mark.slow
def test_lava_horizon_3_avoids_lava_more_than_horizon_1_and_information_gain():
    steps = 5000  # measured at 50,000 steps: T=1 1.16, T=3 0.54 of IG's ratio (docs/explore.md)
    world, ig = explore("lava", "ig", steps)
    _, eg1 = explore("lava", "eg", steps, horizon=1)
    _, eg3 = explore("lava", "eg", steps, horizon=3)
    r_ig, r1, r3 = (lava_visit_ratio(world, r.visit_counts()) for r in (ig, eg1, eg3))
    assert r3 < r1 and r3 < 0.7 * r_ig
    assert eg3.visit_counts().min() > 0  # it still explores every cell, lava included
    _, nov = explore("lava", "novelty", steps)
    assert lava_visit_ratio(world, nov.visit_counts()) > 2 * r_ig  # novelty seeks lava out


# -- noise (sections 4.3.3 and 4.3.4) ------------------------------------------------------


def reliable_share(run):
    a = run.action_counts()
    return (a[1] + a[3]) / a[:4].sum()  # right + down among the moves


@pytest.mark.slow
def test_noisy_actions_information_gain_and_surprise_seek_the_noisy_actions():
    _, ig = explore("noisy-actions-0.1", "ig", 5000)
    _, sur = explore("noisy-actions-0.1", "surprise", 5000)
    _, eg = explore("noisy-actions-0.1", "eg", 5000, horizon=2)
    assert reliable_share(sur) < 0.05 and reliable_share(ig) < 0.45
    assert reliable_share(eg) > reliable_share(ig)  # EG is less drawn to noise than IG


@pytest.mark.slow
@pytest.mark.xfail(strict=True, reason="not reproduced: EG's learning-progress term favours the noisy rows (docs/explore.md)")
def test_noisy_actions_empowerment_gain_prefers_the_reliable_actions():
    _, eg = explore("noisy-actions-0.1", "eg", 5000, horizon=1)
    assert reliable_share(eg) > 0.5


def right_over_left(world, run):
    v, x = run.visit_counts(), world.cells[:, 0]
    mid = (x.min() + x.max()) / 2
    return v[x > mid].sum() / v[x < mid].sum()


@pytest.mark.slow
def test_state_dependent_noise_eg_over_sequences_prefers_the_low_noise_half():
    # section 4.3.4 used the action-sequence variant (A.3.4) with T >= 2; 3 seeds because
    # the halves' ratio varies by about +-0.1 between seeds (docs/explore.md)
    steps, seeds = 3000, (0, 1, 2)
    ratios = {}
    for name, crit, kw in (("eg", "eg", dict(horizon=2, sequences=True)), ("ig", "ig", {}), ("surprise", "surprise", {})):
        ratios[name] = []
        for seed in seeds:
            world, run = explore("state-noise", crit, steps, seed=seed, **kw)
            ratios[name].append(right_over_left(world, run))
    eg, ig, sur = (np.mean(ratios[k]) for k in ("eg", "ig", "surprise"))
    assert eg < 0.8 and max(ratios["eg"]) < min(ratios["ig"])
    assert eg < ig - 0.1 and eg < sur - 0.1
    assert ig > 0.85 and sur > 0.8  # neither IG nor surprise avoids the noisy half much
