"""Policy evaluations report each episode (or flight) as it ends, for a progress bar."""

from lssm_cli.control.runtime import make_collection_policy
from lssm_cli.envs import default_robot_config, make_env
from lssm_cli.evaluate.protocols import PAIRS
from lssm_cli.run.fly_to_marker import evaluate_fly_to_marker
from lssm_cli.run.policy_eval import evaluate_policy


def test_evaluate_policy_reports_every_episode():
    env = make_env("point-mass")
    seen = []
    try:
        summary, eps = evaluate_policy(make_collection_policy("random", default_robot_config("point-mass")), env, episodes=3,
                                       on_episode=lambda done, ep: seen.append((done, ep.num_steps)))
    finally:
        env.close()
    assert seen == [(i + 1, e.num_steps) for i, e in enumerate(eps)] and summary["episodes"] == 3


def test_fly_to_marker_reports_every_flight():
    env = make_env("drone-sim")
    seen = []
    try:
        policy = make_collection_policy("pid-goal", default_robot_config("drone-sim"))
        _, flights = evaluate_fly_to_marker(policy, env, pairs=PAIRS[:2], max_s=0.5, on_flight=lambda done, f: seen.append(done))
    finally:
        env.close()
    assert seen == [1, 2] and len(flights) == 2
