"""Planning at run time (``control/planner.py``: MPPI and gradient ascent) on the point mass,
in an exact model of it: each improves a deliberately weak policy and reaches the known
optimum."""

import itertools

import numpy as np
import pytest
import torch
from torch import nn

from lssm_cli.control.mbac import MBACAgent, MBACParams, MBACRuntime
from lssm_cli.control.planner import GradientPlanner, MPPIPlanner, PlannerParams, attach_planner, planner_params
from lssm_cli.envs import default_robot_config, make_env
from lssm_cli.errors import ConfigError, UsageError
from lssm_cli.models.base import Belief, LatentModel, ModelParams
from lssm_cli.run.policy_eval import evaluate_policy

STEP, COST = 0.2, 0.01  # envs/point_mass.py: p' = clip(p + 0.2 u, -1, 1), r = -(p' - g)^2 - 0.01 u^2


class ExactPointMass(LatentModel):
    """The point mass as a latent model: the state is the (normalised = physical) position."""

    name = "exact-point-mass"
    Params = ModelParams
    presets: dict = {}

    def __init__(self):
        super().__init__(ModelParams(), obs_dim=1, act_dim=1, goal_dim=1)
        self.unused = nn.Parameter(torch.zeros(1))

    @property
    def state_dim(self):
        return 1

    def loss(self, batch, step=0):
        raise NotImplementedError

    def filter(self, x, u, sample=False):
        return x

    def initial_belief(self, batch_size):
        return Belief(state=torch.zeros(batch_size, 1))

    def filter_step(self, belief, u_prev, x, sample=False):
        return Belief(state=x, t=belief.t + 1)

    def imagine(self, state, u, sample=True):
        return (state + STEP * u).clamp(-1.0, 1.0)

    def decode(self, state):
        return state, torch.ones_like(state)

    def reward(self, state, u, g, u_prev):
        return -((self.imagine(state, u) - g) ** 2).sum(-1) - COST * (u**2).sum(-1)


def weak_agent() -> MBACAgent:
    """Policy and value zeroed: the policy holds still (u = 0), V = 0."""
    agent = MBACAgent(ExactPointMass(), MBACParams(hidden=8, layers=1, gamma=1.0))
    for net in (agent.policy.net, agent.value.net):
        nn.init.zeros_(net[-1].weight)
        nn.init.zeros_(net[-1].bias)
    return agent


def optimal_return(p: float, g: float, horizon: int) -> tuple[float, float]:
    """(first action, return) of the optimal plan: minimise sum_t (p_{t+1} - g)^2 + 0.01 u_t^2
    with p_{t+1} = p + 0.2 sum_{i<=t} u_i, |u_t| <= 1 (a convex QP; the positions stay between
    p and g, inside the clip), by projected gradient descent in float64 to convergence."""
    a = STEP * np.tril(np.ones((horizon, horizon)))
    b = np.full(horizon, p - g)
    step = 1.0 / (2.0 * (np.linalg.eigvalsh(a.T @ a).max() + COST))
    u = np.zeros(horizon)
    for _ in range(20_000):
        u = np.clip(u - step * (2.0 * a.T @ (a @ u + b) + 2.0 * COST * u), -1.0, 1.0)
    return float(u[0]), float(-(((a @ u + b) ** 2).sum() + COST * (u**2).sum()))


def _inputs(p, g):
    t = lambda v: torch.tensor([[v]], dtype=torch.float32)  # noqa: E731
    return t(p), t(g), torch.zeros(1, 0), torch.zeros(1, 1)


PLANNERS = {"mppi": (MPPIPlanner, {}), "grad": (GradientPlanner, {"iterations": 60, "lr": 0.3})}


@pytest.mark.parametrize("name", PLANNERS)
@pytest.mark.parametrize("p, g", [(-0.8, 0.7), (0.5, 0.45), (0.3, -0.6), (0.9, 0.9)])
def test_the_planners_improve_a_weak_policy_to_the_known_optimum(name, p, g):
    cls, settings = PLANNERS[name]
    params = PlannerParams(horizon=4, **settings)
    planner = cls(weak_agent(), params, gamma=1.0)
    planner.reset(torch.Generator().manual_seed(1))
    state, goal, prev, u_last = _inputs(p, g)
    u = float(planner.plan(state, goal, prev, u_last))
    u_opt, best = optimal_return(p, g, params.horizon)
    still = planner.score(state, goal, prev, u_last, torch.zeros(1, params.horizon, 1)).item()
    planned = planner.score(state, goal, prev, u_last, planner.mean.unsqueeze(0)).item()
    assert still == pytest.approx(-params.horizon * (p - g) ** 2, abs=1e-6)  # the weak policy's imagined return
    assert planner.last["policy_return"] == pytest.approx(still, abs=1e-6)
    assert still - 1e-6 <= planned <= best + 1e-6  # never worse than the policy, never better than the optimum
    assert planned >= best - 0.01 * (best - still) - 1e-4, (still, planned, best)  # 99% of the gap closed
    assert u == pytest.approx(u_opt, abs=0.05)


def test_mppi_matches_an_exhaustive_search_of_a_tiny_problem():
    """Horizon 2, every pair of 81 actions: the plan is at least as good as the grid's best."""
    agent = weak_agent()
    planner = MPPIPlanner(agent, PlannerParams(horizon=2, samples=64, policy_samples=4, elites=8), gamma=0.9)
    planner.reset(torch.Generator().manual_seed(2))
    state, goal, prev, u_last = _inputs(-0.5, 0.1)
    planner.plan(state, goal, prev, u_last)
    grid = torch.linspace(-1.0, 1.0, 81)
    seqs = torch.tensor(list(itertools.product(grid.tolist(), repeat=2))).unsqueeze(-1)
    exhaustive = planner.score(state, goal, prev, u_last, seqs).max().item()
    planned = planner.score(state, goal, prev, u_last, planner.mean.unsqueeze(0)).item()
    assert planned >= exhaustive - 1e-3, (planned, exhaustive)


def test_the_plan_warm_starts_the_next_step_and_repeats_for_one_seed():
    agent = weak_agent()
    state, goal, prev, u_last = _inputs(-0.6, 0.6)
    threads, actions = torch.get_num_threads(), []
    for _ in range(2):
        planner = MPPIPlanner(agent, PlannerParams(horizon=3, iterations=2), gamma=1.0)
        planner.reset(torch.Generator().manual_seed(5))
        actions.append([float(planner.plan(state, goal, prev, u_last)) for _ in range(2)])
        kept = planner.mean.clone()
    assert actions[0] == actions[1]
    assert torch.get_num_threads() == threads  # planning on one thread leaves torch's setting as it was
    planner.reset(torch.Generator().manual_seed(5))
    assert planner.mean is None and kept.shape == (3, 1)


@pytest.mark.parametrize("name", PLANNERS)
def test_an_mbac_runtime_with_a_planner_reaches_the_optimal_return_in_the_env(name):
    robot = default_robot_config("point-mass")
    env = make_env("point-mass")
    weak = MBACRuntime(weak_agent(), robot, deterministic=True, source="weak")
    fast = {"grad": {"iterations": 20, "lr": 0.3}}.get(name, {})  # the warm start carries the search on
    planned = attach_planner(MBACRuntime(weak_agent(), robot, deterministic=True, source="weak"), name,
                             {"horizon": 3, **fast})
    assert weak.params().get("planner") is None and planned.params()["planner"]["horizon"] == 3
    assert planned.params()["planner"]["name"] == name
    r_weak = evaluate_policy(weak, env, episodes=4, seed=3)[0]["return_mean"]
    r_plan = evaluate_policy(planned, env, episodes=4, seed=3)[0]["return_mean"]

    class Oracle:
        name = "oracle"

        def params(self):
            return {}

        def reset(self, rng, obs):
            pass

        def act(self, obs):
            return np.array([env.unwrapped.optimal_action()])

    r_opt = evaluate_policy(Oracle(), env, episodes=4, seed=3)[0]["return_mean"]
    assert r_weak < r_opt - 1.0  # holding still is far from the optimum
    assert r_plan == pytest.approx(r_opt, abs=0.02 * abs(r_opt) + 0.01), (r_weak, r_plan, r_opt)
    env.close()


def test_planner_settings_and_policies_are_checked():
    with pytest.raises(ConfigError, match="policy_samples"):
        planner_params({"samples": 8, "policy_samples": 8})
    with pytest.raises(ConfigError, match="elites"):
        planner_params({"samples": 8, "policy_samples": 2, "elites": 9})
    with pytest.raises(ConfigError, match="horizn"):
        planner_params({"horizn": 3})
    with pytest.raises(UsageError, match="unknown planner 'cem'"):
        attach_planner(object(), "cem")
    with pytest.raises(UsageError, match="needs an MBAC policy"):
        attach_planner(object(), "mppi")


def test_the_gradient_planner_keeps_the_policys_plan_when_the_search_does_worse():
    """With a step size far too large the search overshoots; the plan is then the policy's."""
    planner = GradientPlanner(weak_agent(), PlannerParams(horizon=3, iterations=1, lr=50.0), gamma=1.0)
    planner.reset(torch.Generator().manual_seed(0))
    state, goal, prev, u_last = _inputs(0.4, 0.45)  # one step of 50 overshoots to +1
    assert float(planner.plan(state, goal, prev, u_last)) == 0.0
    assert planner.last["best_return"] == planner.last["policy_return"] == pytest.approx(-3 * 0.05**2, abs=1e-6)
