"""The compiled Blahut-Arimoto loop (``blahut_arimoto.cpp`` via ``explore/native.py``) against
the numpy loop it replaces, which stays the reference and the fallback."""

import os
import shutil
import warnings

import numpy as np
import pytest

from lssm_cli.explore import native
from lssm_cli.explore.empowerment import blahut_arimoto, t_step_channels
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
