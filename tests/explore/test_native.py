"""The compiled Blahut-Arimoto loop and channel builder (``blahut_arimoto.cpp`` via
``explore/native.py``) against the numpy code they replace, which stays the reference and the
fallback."""

import os
import shutil
import warnings

import numpy as np
import pytest

from lssm_cli.explore import native
from lssm_cli.explore.empowerment import blahut_arimoto, candidate_empowerment, t_step_channels
from lssm_cli.explore.explorers import EG_TIE_TOL, first_best
from lssm_cli.explore.grid import load_grid
from lssm_cli.explore.model import DirichletModel
from lssm_cli.explore.run import ExplorationRun, ExploreConfig
from tests.conftest import EXAMPLES

GRIDS = EXAMPLES / "grids"

needs_compiler = pytest.mark.skipif(
    (shutil.which("c++") is None and shutil.which("g++") is None) or os.environ.get("LSSM_NATIVE") == "0",
    reason="the native loop is off (LSSM_NATIVE=0) or cannot be built (no C++ compiler)")


def _grid_channels(steps=400, seed=0, k=7):
    """T = 3 channels of a learned 7x7-room model (125 inputs, 49 outputs)."""
    rng = np.random.default_rng(seed)
    m = DirichletModel(49, 5)
    for _ in range(steps):
        s, a = rng.integers(49), rng.integers(5)
        m.update(s, a, int((s + [0, 1, -1, 7, -7][a]) % 49))
    return t_step_channels(m.predictive, np.arange(k), 3)


def _channels():
    rng = np.random.default_rng(4)
    zeros = rng.dirichlet(np.full(9, 0.3), size=(3, 13))
    zeros[:, :, 2] = 0.0  # a column of zeros (r_j = 0) and one-hot rows (0 ln 0)
    zeros[0, 4] = np.eye(9)[5]
    zeros /= zeros.sum(-1, keepdims=True)
    return [_grid_channels(), zeros, rng.dirichlet(np.full(3, 0.5), size=(5, 2)), np.eye(17)[None]]


@needs_compiler
@pytest.mark.parametrize("case", range(4))
def test_compiled_loop_equals_the_numpy_loop(case):
    assert native.kernel() is not None, "the native loop did not build"
    c = _channels()[case]
    ref, nat = blahut_arimoto(c, native=False), blahut_arimoto(c)
    np.testing.assert_array_equal(nat.iterations, ref.iterations)  # the same stopping iteration
    np.testing.assert_allclose(nat.capacity, ref.capacity, rtol=0, atol=1e-13)
    np.testing.assert_allclose(nat.source, ref.source, rtol=0, atol=1e-13)


@needs_compiler
def test_compiled_loop_with_a_warm_start_and_the_iteration_cap():
    c = _grid_channels(k=3)
    init = np.random.default_rng(1).dirichlet(np.ones(c.shape[1]), size=3)
    for kw in ({"init": init}, {"tol": 0.0, "max_iter": 9}, {"tol": 0.0, "max_iter": 1}):
        ref, nat = blahut_arimoto(c, native=False, **kw), blahut_arimoto(c, **kw)
        np.testing.assert_array_equal(nat.iterations, ref.iterations)
        np.testing.assert_allclose(nat.capacity, ref.capacity, rtol=0, atol=1e-13)
        np.testing.assert_allclose(nat.source, ref.source, rtol=0, atol=1e-13)
    assert (blahut_arimoto(c, tol=0.0, max_iter=9).iterations == 9).all()


@needs_compiler
def test_compiled_batch_gives_the_bits_of_one_problem_at_a_time():
    c = _grid_channels(k=4)
    batch = blahut_arimoto(c)
    for i in range(len(c)):
        one = blahut_arimoto(c[i])
        assert one.capacity == batch.capacity[i] and one.iterations == batch.iterations[i]
        np.testing.assert_array_equal(one.source, batch.source[i])


@needs_compiler
def test_explore_chooses_the_same_actions_with_either_loop(monkeypatch):
    world = load_grid(GRIDS / "empty-room.txt")
    runs = []
    for use_native in (True, False):
        monkeypatch.setenv("LSSM_NATIVE", "1" if use_native else "0")
        monkeypatch.setattr(native, "_loaded", {})
        run = ExplorationRun(world, ExploreConfig(criterion="eg", horizon=3, steps=150, seed=0))
        run.advance()
        runs.append(run)
    np.testing.assert_array_equal(runs[0].actions, runs[1].actions)
    np.testing.assert_allclose(runs[0].scores, runs[1].scores, rtol=0, atol=1e-12)
    # step 2: right and down are equal by the room's diagonal symmetry; the loops order them
    # differently in the last bits, the tie rule gives both the first (right)
    assert abs(runs[0].scores[2, 1] - runs[0].scores[2, 3]) < EG_TIE_TOL
    assert runs[0].choices[2] == runs[1].choices[2] == 1


def _candidates(s_n, a_n, horizon, k=6, j=1, seed=0):
    """A learned model and k candidates that replace j rows each (some padding)."""
    rng = np.random.default_rng(seed)
    m = DirichletModel(s_n, a_n)
    for _ in range(20 * s_n):
        s, a = rng.integers(s_n), rng.integers(a_n)
        m.update(s, a, int((s + [0, 1, -1, 7, -7][a % 5]) % s_n))
    states = rng.integers(s_n, size=k)
    rows = np.stack([rng.integers(s_n, size=(k, j)), rng.integers(a_n, size=(k, j))], axis=-1)
    rows[0] = -1  # the base model itself
    rows[1, 0] = [states[1], 0]  # a row of the start state
    return m.predictive, states, rows, rng.dirichlet(np.ones(s_n), size=(k, j))


# (S, A, T, J): the 7x7 room's sizes (rows of 7 AVX-512 vectors), T = 1, a row that is no whole
# number of vectors at the runtime length (S = 70), several replaced rows per candidate
SIZES = [(49, 5, 3, 1), (49, 5, 1, 1), (10, 3, 2, 2), (70, 4, 2, 1), (5, 2, 4, 3)]


@needs_compiler
@pytest.mark.parametrize("size", SIZES)
def test_compiled_channels_and_empowerment_equal_numpy(size):
    s_n, a_n, t_n, j = size
    pred, states, rows, new = _candidates(s_n, a_n, t_n, j=j)
    ref_chan = t_step_channels(pred, states, t_n, rows, new)
    chan = np.empty_like(ref_chan)
    native.library().lssm_t_step_channels(np.ascontiguousarray(pred), s_n, a_n, t_n, states, len(states), rows, j, new, chan)
    np.testing.assert_allclose(chan, ref_chan, rtol=0, atol=1e-15)
    init = np.random.default_rng(2).dirichlet(np.ones(a_n**t_n), size=len(states))
    for kw in ({}, {"init": init}, {"tol": 0.0, "max_iter": 5}):
        ref = blahut_arimoto(ref_chan, native=False, **kw)
        got = candidate_empowerment(pred, states, t_n, rows, new, **kw)
        np.testing.assert_array_equal(got.iterations, ref.iterations)
        np.testing.assert_allclose(got.capacity, ref.capacity, rtol=0, atol=1e-13)
        np.testing.assert_allclose(got.source, ref.source, rtol=0, atol=1e-13)
    alone = candidate_empowerment(pred, states[2], t_n, rows[2:3], new[2:3])  # batch-invariant
    assert alone.capacity[0] == candidate_empowerment(pred, states, t_n, rows, new).capacity[2]


@needs_compiler
def test_every_compiled_level_equals_numpy():
    """The AVX-512, AVX2 and baseline x86-64 code (each where this CPU runs it)."""
    lib = native.library()
    pred, states, rows, new = _candidates(49, 5, 3)
    ref = blahut_arimoto(t_step_channels(pred, states, 3, rows, new), native=False)
    top = lib.lssm_force_level(0)
    try:
        for level in sorted({1, min(3, top), top}):
            lib.lssm_force_level(level)
            got = candidate_empowerment(pred, states, 3, rows, new)
            np.testing.assert_array_equal(got.iterations, ref.iterations)
            np.testing.assert_allclose(got.capacity, ref.capacity, rtol=0, atol=1e-13)
    finally:
        lib.lssm_force_level(0)


def test_candidate_empowerment_without_the_library_is_the_numpy_composition(monkeypatch):
    monkeypatch.setattr(native, "_loaded", {"lib": None})
    pred, states, rows, new = _candidates(10, 3, 2)
    got = candidate_empowerment(pred, states, 2, rows, new)
    ref = blahut_arimoto(t_step_channels(pred, states, 2, rows, new), native=False)
    np.testing.assert_array_equal(got.capacity, ref.capacity)


def test_first_best_ties_within_the_tolerance_go_to_the_first():
    s = np.array([0.1, 0.3, 0.3 + 5e-13, 0.2])
    assert first_best(s) == 2 and first_best(s, EG_TIE_TOL) == 1
    assert first_best(np.array([0.1, 0.3, 0.3 + 1e-9]), EG_TIE_TOL) == 2


def test_build_failure_falls_back_to_numpy_with_one_warning(monkeypatch, tmp_path):
    monkeypatch.setattr(native, "_loaded", {})
    monkeypatch.delenv("LSSM_NATIVE", raising=False)
    monkeypatch.setenv("LSSM_CACHE_DIR", str(tmp_path))
    monkeypatch.setenv("CXX", str(tmp_path / "no-such-compiler"))
    c = _channels()[1]
    with pytest.warns(UserWarning, match="native Blahut-Arimoto loop unavailable"):
        res = blahut_arimoto(c)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        again = blahut_arimoto(c)  # decided once per process
    ref = blahut_arimoto(c, native=False)
    np.testing.assert_array_equal(res.capacity, ref.capacity)
    np.testing.assert_array_equal(again.source, ref.source)
    assert not list(tmp_path.glob("native/*.so"))


@pytest.mark.parametrize("use_native", [True, False])
def test_candidates_out_of_range_are_refused_before_the_compiled_step_indexes_them(use_native):
    """The compiled step indexes states and rows unchecked: a bad index must raise, not read
    out of bounds (a negative state counts from the end, as numpy's indexing does)."""
    from lssm_cli.explore.empowerment import empowerment

    pred, states, rows, new = _candidates(10, 3, 2)
    assert empowerment(pred, -1, 1) == pytest.approx(empowerment(pred, 9, 1), abs=1e-15)
    with pytest.raises(IndexError):
        candidate_empowerment(pred, np.array([10**7]), 2, native=use_native)
    with pytest.raises(ValueError, match="horizon"):
        candidate_empowerment(pred, states, 0, native=use_native)
    with pytest.raises(ValueError, match="new_rows"):
        candidate_empowerment(pred, states, 2, rows, None, native=use_native)
    bad = rows.copy()
    bad[1, 0] = [3, 5]  # action 5 of 3
    with pytest.raises(IndexError):
        candidate_empowerment(pred, states, 2, bad, new, native=use_native)


def _learned_room(steps=20_000, seed=3):
    """Counts of a sharp model of the 7x7 room (random transitions, about 80 per (s, a)): the
    late-run regime, where Blahut-Arimoto runs hundreds of iterations and many q_i underflow."""
    world = load_grid(GRIDS / "empty-room.txt")
    rng = np.random.default_rng(seed)
    s, a = rng.integers(world.num_states, size=steps), rng.integers(world.num_actions, size=steps)
    counts = np.zeros((world.num_states, world.num_actions, world.num_states), dtype=np.int64)
    np.add.at(counts, (s, a, world.successor[s, a]), 1)
    return world, counts


@needs_compiler
def test_compiled_loop_equals_numpy_on_a_sharp_model():
    world, counts = _learned_room()
    m = DirichletModel(world.num_states, world.num_actions, counts=counts)
    c = t_step_channels(m.predictive, np.array([0, 8, 24, 48]), 3)
    ref, nat = blahut_arimoto(c, native=False), blahut_arimoto(c)
    assert ref.iterations.min() > 100  # the regime of a long run's later steps
    np.testing.assert_array_equal(nat.iterations, ref.iterations)
    np.testing.assert_allclose(nat.capacity, ref.capacity, rtol=0, atol=1e-13)
    np.testing.assert_allclose(nat.source, ref.source, rtol=0, atol=1e-13)


@needs_compiler
def test_explore_from_a_learned_model_chooses_the_same_actions_with_either_loop(monkeypatch):
    world, counts = _learned_room()
    runs = []
    for use_native in (True, False):
        monkeypatch.setenv("LSSM_NATIVE", "1" if use_native else "0")
        monkeypatch.setattr(native, "_loaded", {})
        run = ExplorationRun(world, ExploreConfig(criterion="eg", horizon=3, steps=30, seed=1))
        run.model.set_counts(counts)
        run.advance()
        runs.append(run)
    np.testing.assert_array_equal(runs[0].actions, runs[1].actions)
    np.testing.assert_allclose(runs[0].scores, runs[1].scores, rtol=0, atol=1e-12)
