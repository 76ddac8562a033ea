"""Thesis Table 2.2 on the time-varying pendulum, reacher and cheetah (section 2.4.6), at a
small scale, and the latent probes of figure 2.10.

Run: nice -n 10 python benchmarks/chapter2.py [--env pendulum-tv|...|maze-3ball] [--preset small] [--episodes 150]
     [--episode-steps 250] [--steps 3000] [--seeds 0,1] [--eval-episodes 100]
     [--models slds-dvbf,...] [--params '{"beta": 1.0}'] [--tag NAME] [--out DIR]
(the README's figures: these defaults, and ``--steps 1000``). Data and checkpoints already in
``DIR`` are reused. ``--params`` overrides hyperparameters of every model it names fields of
(an ablation; ``--tag`` names its checkpoints and results so several share one ``DIR``).

``--env switching-box``: the 2-D point mass with friction and spring regions
(``lssm_cli.envs.switching_box``), uniform random forces, 300 episodes of 100 steps by
default; evaluation episodes of 60 steps, filter 50, predict 10; probes of the velocity,
the region (one-vs-rest F1 of the spring and high-friction regions) and wall bounces.

``--env maze-3ball``: thesis Table 2.1's protocol on the three balls in a maze
(``lssm_cli.envs.maze``; positions observed), uniform random forces, 1500 episodes of 20
steps by default (the thesis: 50,000; training windows are whole episodes); 100 evaluation
episodes of 20 steps (seed 1), filter 10 observations, predict 10 open loop; MSE at 1, 5 and
10 steps beside Table 2.1's (whose static baseline repeats the first observation, ours the
last filtered one); probes of the six velocities (their mean R², the thesis's 0.92 from z),
wall contacts (any ball, ball 0: F1, the thesis's 0.46 from s with a decision tree) and
ball-ball collisions, from step 3 on.

``--env reacher-tv`` / ``cheetah-tv``: dm_control's reacher (link masses 25-400%) and
cheetah (mass, damping, stiffness 50-200%) with time-varying physics, positions only, the
pendulum's protocol and data sizes; probes of joint velocities and the scales. ``--preset``
picks the models' preset (Table A.3's ``reacher-tv`` etc.; the harness's TRAIN settings,
batch 32 and short windows, still apply over it).

Data: ``--episodes`` episodes of ``--episode-steps`` steps of ``pendulum-tv`` (orientation
only; mass, length, damping redrawn with probability 0.005 per step in 50-200%) under the
thesis's Ornstein-Uhlenbeck exploration (damping 0.05, std 0.2), collection seed 0. The
thesis used 1000 episodes of 500 steps.

Models: SLDS-DVBF, DVBF-Fusion (the SLDS-DVBF with one base system), RSSM and LSTM, each the
``small`` preset (SLDS-DVBF: z 8, s 4, 4 base systems; the thesis's pendulum: z 16, s 32),
trained ``--steps`` Adam steps on windows of 32-48 steps, batch 32, one torch thread, one
run per seed of ``--seeds`` (the thesis: batch 256, 10 runs).

Protocol (Table 2.2): ``--eval-episodes`` fresh episodes of 89 steps (evaluation seed 1),
the physics drawn at reset, changed once after 50 steps and then fixed (``change_at=50``,
no random changes); each model filters the first 80 observations and predicts the next 10
open loop under the recorded actions (20 sampled rollouts, their mean); RMSE at 1, 5 and 10
steps on the normalised observations (cos, sin of the angle), mean ± std over the runs.

Probes (``evaluate.probes``): on the held-out episodes of the training data (the models'
validation split), ridge R² of the angular velocity and of the mass, length and damping,
from each part of the state and from the observations, and the best correlation of a
dimension of s with each parameter; from step 10 on.

``--adaptation`` (figure 2.9, ``evaluate.adaptation``): instead of Table 2.2,
``--eval-episodes`` fresh episodes of 150 steps (seed 2) changed once after 50 steps, and
their controls: the same seeds (start state, actions) with the new physics from the start
and no change. Each model (checkpoints in ``DIR`` reused, else trained as above) filters
every whole episode and predicts 1 and 10 steps open loop from every filter step (20
rollouts): the RMSE over the launch step's offset from the change, the static baseline's
too, and the recovery: the first offset from which the error (averaged over 5 offsets)
stays within 20% of the controls'. Writes ``DIR/[TAG-]ENV-PRESET-adaptation.json`` and
``.png`` (datasets ``ENV-adapt-change-N.h5``, ``ENV-adapt-control-N.h5``).

Writes ``DIR/[TAG-]ENV-PRESET-results.json`` (datasets ``ENV-train.h5``, ``ENV-eval.h5`` and checkpoints keyed by env and preset too, so runs of other envs or presets into one folder reuse nothing of each other) and prints the tables in markdown.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import gymnasium
import numpy as np
import torch

from lssm_cli.control.runtime import make_collection_policy
from lssm_cli.data.sequences import Sequences
from lssm_cli.data.store import DatasetWriter
from lssm_cli.envs import default_robot_config, make_env, resolve_env_id
from lssm_cli.evaluate.adaptation import (
    TOL,
    adaptation_curves,
    adaptation_summary,
    change_steps,
)
from lssm_cli.evaluate.adaptation_plots import plot_adaptation
from lssm_cli.evaluate.model_eval import evaluate_model, evaluation_windows, prediction_examples
from lssm_cli.evaluate.probes import probe_model
from lssm_cli.models import model_class
from lssm_cli.models.train import FitConfig, fit, load_model
from lssm_cli.run.collect import episode_seeds, run_episode

MODELS = ("slds-dvbf", "dvbf-fusion", "rssm", "lstm")
THESIS = {
    "pendulum-tv": {"lstm": (0.063, 0.032), "rssm": (0.053, 0.019), "dvbf-fusion": (0.044, 0.006), "slds-dvbf": (0.037, 0.005)},
    "reacher-tv": {"lstm": (0.0319, 0.0052), "rssm": (0.0217, 0.0080), "dvbf-fusion": (0.0157, 0.0028),
                   "slds-dvbf": (0.0150, 0.0019)},
    "cheetah-tv": {"lstm": (0.111, 0.041), "rssm": (0.076, 0.004), "dvbf-fusion": (0.130, 0.008), "slds-dvbf": (0.098, 0.005)},
}
"""Table 2.2: RMSE at 10 steps, mean ± std over 10 training runs, per env."""
TABLE21 = {
    "maze-3ball": {"static": (1.40e-2, 5.74e-1, 2.65), "lstm": (7.20e-3, 1.58e-1, 2.60e-1), "dvbf-fusion": (4.33e-3, 2.03e-2, 4.88e-2),
                   "slds-dvbf": (1.30e-3, 5.52e-3, 1.38e-2)},
}
"""Table 2.1: MSE at 1, 5, 10 steps (one run; SLDS-DVBF: Gaussian switching, "Ours (Normal)")."""
TRAIN = {"threads": 1, "batch_size": 32, "min_window": 32, "max_window": 48, "log_every": 250, "checkpoint_every": 100_000,
         "val_windows": 32}
HORIZONS, CHANGE_AT = (1, 5, 10), 50
ENVS = {
    # env: (probe keys, exploration, filter steps, evaluation episode steps, kwargs of the evaluation episodes,
    #       default training episodes and their steps)
    "pendulum-tv": (("velocity", "mass", "length", "damping"), "ou", 80, 89,
                    {"change_prob": 0.0, "change_at": CHANGE_AT}, 150, 250),
    "reacher-tv": (("velocity_shoulder", "velocity_wrist", "mass_scale"), "ou", 80, 89,
                   {"change_prob": 0.0, "change_at": CHANGE_AT}, 150, 250),
    "cheetah-tv": (("velocity_rootz", "velocity_rooty", "velocity_bthigh", "velocity_fthigh", "mass_scale",
                    "damping_scale", "stiffness_scale"), "ou", 80, 89, {"change_prob": 0.0, "change_at": CHANGE_AT}, 150, 250),
    "switching-box": (("velocity_x", "velocity_y", "spring", "high_friction", "wall"), "random", 50, 60, {}, 300, 100),
    "maze-3ball": ((*(f"velocity_{a}{i}" for i in range(3) for a in "xy"), "wall", "wall0", "collision"), "random", 10, 20,
                   {}, 1500, 20),
}
PROBE_SKIP = {"maze-3ball": 3}
"""Observations the filter sees before its state is probed, where not 10 (short episodes)."""
DERIVED = {"spring": ("region", 2), "high_friction": ("region", 0)}
"""Probe keys made from a recorded one: (key, value) -> the flag key == value."""


def record(path: Path, env_name: str, episodes: int, seed: int, options=None, **env_kwargs) -> None:
    """``episodes`` episodes of ``env_name`` built with ``env_kwargs`` under its exploration
    (``ENVS``), seeded as ``lssm collect --seed`` seeds them; ``options``: each episode's reset options."""
    robot = default_robot_config(env_name)
    env = make_env(env_name, **env_kwargs)
    if options is not None:
        env = ResetOptions(env, options)
    explore = ENVS[env_name][1]
    policy = make_collection_policy(explore, robot, {})
    with DatasetWriter(path, robot_config=robot, env_id=resolve_env_id(env_name), policy=explore, seed=seed,
                       durable=False) as w:
        for i in range(episodes):
            w.add(run_episode(env, policy, *episode_seeds(seed, i)))
    env.close()


class ResetOptions(gymnasium.Wrapper):
    """Resets ``env`` with the next of ``options`` each time."""

    def __init__(self, env, options):
        super().__init__(env)
        self.options = list(options)

    def reset(self, *, seed=None, options=None):
        return self.env.reset(seed=seed, options=self.options.pop(0))


def probes(ckpt: Path, data: Path, keys, skip: int = 10) -> dict:
    model, meta = load_model(ckpt)
    every = Sequences.from_datasets([data], robot=meta.robot, keep_raw=True)
    for ep in every.raw:
        ep.infos.update({name: (np.asarray(ep.infos[key]) == value).astype(np.float64)
                         for name, (key, value) in DERIVED.items() if name in keys})
    return probe_model(model, every, meta, keys, skip=skip)[0]["keys"]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--env", default="pendulum-tv", choices=sorted(ENVS))
    ap.add_argument("--episodes", type=int, default=None)
    ap.add_argument("--episode-steps", type=int, default=None)
    ap.add_argument("--eval-episodes", type=int, default=100)
    ap.add_argument("--steps", type=int, default=3000)
    ap.add_argument("--seeds", default="0,1")
    ap.add_argument("--models", default=",".join(MODELS))
    ap.add_argument("--preset", default="small", help="model and training preset (small; thesis; pendulum-tv, "
                    "reacher-tv, cheetah-tv: Table A.3; maze-3ball: Table A.2); the harness's TRAIN settings apply over it")
    ap.add_argument("--params", default="{}", help="JSON of model hyperparameters (those a model has)")
    ap.add_argument("--tag", default="", help="prefix of checkpoints and results (an ablation)")
    ap.add_argument("--out", type=Path, default=Path("chapter2-bench"))
    ap.add_argument("--adaptation", action="store_true", help="figure 2.9's adaptation protocol instead of Table 2.2")
    args = ap.parse_args()
    if args.adaptation and args.env not in ADAPT_ENVS:
        ap.error(f"--adaptation needs a time-varying env: {', '.join(ADAPT_ENVS)}")
    keys, _, filter_steps, eval_steps, eval_kwargs, episodes, episode_steps = ENVS[args.env]
    overrides, tag = json.loads(args.params), f"{args.tag}-" if args.tag else ""
    torch.set_num_threads(1)
    args.out.mkdir(parents=True, exist_ok=True)
    train, evaluation = args.out / f"{args.env}-train.h5", args.out / f"{args.env}-eval.h5"
    t0 = time.perf_counter()
    if not train.exists():
        record(train, args.env, args.episodes or episodes, 0, episode_steps=args.episode_steps or episode_steps)
    if args.adaptation:
        return adaptation(args, train, tag, overrides)
    if not evaluation.exists():
        record(evaluation, args.env, args.eval_episodes, 1, episode_steps=eval_steps, **eval_kwargs)
    print(f"data: {time.perf_counter() - t0:.0f} s")
    eval_data = Sequences.from_datasets([evaluation])
    eval_windows = len(list(evaluation_windows(eval_data, filter_steps + max(HORIZONS), max_windows=0)))
    results: dict = {"settings": {k: str(v) for k, v in vars(args).items()}, "train": TRAIN, "runs": {}}
    for kind in args.models.split(","):
        for seed in (int(s) for s in args.seeds.split(",")):
            t1 = time.perf_counter()
            ckpt, params = trained(args, kind, seed, train, tag, overrides)
            fit_s = time.perf_counter() - t1
            model, _ = load_model(ckpt)
            m = evaluate_model(model, eval_data, filter_steps=filter_steps, horizons=HORIZONS, samples=20, seed=0,
                               max_windows=0)
            run = {"rmse": m["model"]["rmse"], "static_rmse": m["static"]["rmse"], "mse": m["model"]["mse"],
                   "static_mse": m["static"]["mse"], "windows": eval_windows, "fit_seconds": fit_s, "params": params,
                   "probes": probes(ckpt, train, keys, PROBE_SKIP.get(args.env, 10))}
            if hasattr(model, "diagnostics"):  # the SLDS-DVBF's information flow over the filtered steps
                x = torch.from_numpy(np.stack([e[:filter_steps] for e in eval_data.x]))
                run["diagnostics"] = model.diagnostics(x, torch.from_numpy(np.stack([e[:filter_steps] for e in eval_data.u])))
            results["runs"][f"{kind}-{seed}"] = run
            print(f"{kind} seed {seed}: RMSE@10 {run['rmse']['10']:.4f} (static {run['static_rmse']['10']:.4f}), "
                  f"fit {fit_s:.0f} s", flush=True)
            (args.out / f"{tag}{args.env}-{args.preset}-results.json").write_text(json.dumps(results, indent=2))
    report(results, args.models.split(","), keys, args.env)


def trained(args, kind: str, seed: int, train: Path, tag: str, overrides: dict) -> tuple[Path, dict]:
    """The checkpoint of ``kind`` and ``seed`` in ``args.out`` (trained now if absent; keyed by
    env and preset, so runs of others reuse nothing of it) and the overrides it takes."""
    ckpt = args.out / f"{tag}{args.env}-{args.preset}-{kind}-{seed}.ckpt"
    fields = model_class(kind).Params.model_fields
    params = {k: v for k, v in overrides.items() if k in fields}
    if not ckpt.exists():
        fit([train], ckpt, FitConfig(model=kind, preset=args.preset, params=params, train=TRAIN), steps=args.steps, seed=seed)
    return ckpt, params


ADAPT = {"steps": 150, "change_at": CHANGE_AT, "before": 40, "horizons": (1, 10), "samples": 20, "seed": 2,
         "tol": TOL, "smooth": 5, "soon": 10, "late": 20, "figure_filter": 80, "figure_predict": 40}
"""The adaptation protocol's episodes (length, change step, seed), window, summary and figure."""
ADAPT_ENVS = {"pendulum-tv": ("mass", "length", "damping"), "reacher-tv": ("mass_scale",),
              "cheetah-tv": ("mass_scale", "damping_scale", "stiffness_scale")}
"""The time-varying envs and the recorded parameters whose change is t_c."""


def adaptation(args, train: Path, tag: str, overrides: dict) -> None:
    """Figure 2.9's protocol (module doc): curves and recovery per model and seed, a table and a figure."""
    data, keys = {}, ADAPT_ENVS[args.env]
    for part in ("change", "control"):  # the control: the same seeds with the new physics from the start
        path = args.out / f"{args.env}-adapt-{part}-{args.eval_episodes}.h5"
        if not path.exists():
            new = None if part == "change" else [{"parameters": {k: float(ep.infos[k][-1]) for k in keys}}
                                                 for ep in data["change"].raw]
            record(path, args.env, args.eval_episodes, ADAPT["seed"], options=new, episode_steps=ADAPT["steps"],
                   change_prob=0.0, change_at=ADAPT["change_at"] if part == "change" else None)
        data[part] = Sequences.from_datasets([path], keep_raw=True)
    steps = change_steps(data["change"].raw, keys)
    if set(steps) != {ADAPT["change_at"]} or set(change_steps(data["control"].raw, keys)) != {None}:
        raise SystemExit(f"{args.env}: the adaptation episodes do not change once at step {ADAPT['change_at']}")
    kinds, out, rows = args.models.split(","), {"settings": {k: str(v) for k, v in vars(args).items()}, "protocol": ADAPT,
                                                "runs": {}}, []
    summary = {k: ADAPT[k] for k in ("tol", "smooth", "soon", "late")}
    for kind in kinds:
        runs = []
        for seed in (int(s) for s in args.seeds.split(",")):
            t1 = time.perf_counter()
            model, _ = load_model(trained(args, kind, seed, train, tag, overrides)[0])
            t2 = time.perf_counter()
            curves = adaptation_curves(model, data["change"], steps, control=data["control"], horizons=ADAPT["horizons"],
                                       before=ADAPT["before"], samples=ADAPT["samples"], seed=0)
            runs.append(curves)
            out["runs"][f"{kind}-{seed}"] = {"curves": curves, "summary": adaptation_summary(curves, **summary),
                                            "fit_or_load_seconds": t2 - t1, "eval_seconds": time.perf_counter() - t2}
            s = out["runs"][f"{kind}-{seed}"]["summary"]["model"]["10"]
            print(f"{kind} seed {seed}: 10-step RMSE before {s['before']:.4f}, peak {s['peak']:.4f}, late {s['late']:.4f} "
                  f"(control {s['late_control']:.4f}), recovery {s['recovery']}; eval {time.perf_counter() - t2:.0f} s",
                  flush=True)
            if seed == int(args.seeds.split(",")[0]):
                ex = prediction_examples(model, data["change"], filter_steps=ADAPT["figure_filter"],
                                         horizon=ADAPT["figure_predict"], windows=1)[0]
        rows.append((kind, ex, runs))
        (args.out / f"{tag}{args.env}-{args.preset}-adaptation.json").write_text(json.dumps(out, indent=2))
    figure = plot_adaptation(rows, ADAPT["change_at"], args.out / f"{tag}{args.env}-{args.preset}-adaptation.png")
    adaptation_report(out["runs"], kinds)
    print(f"\nfigure: {figure}")


def adaptation_report(runs: dict, kinds) -> None:
    def cell(values, fmt=".4f"):
        return f"{np.mean(values):{fmt}} ± {np.std(values):{fmt}}"

    def steps(values):
        got = [v for v in values if v is not None]
        each = ", ".join("never" if v is None else str(v) for v in values)
        return (cell(got, ".1f") if len(got) == len(values) else f"{len(got)}/{len(values)} recover") + f" ({each})"

    first = next(iter(runs.values()))["summary"]
    (a0, a1), (l0, l1) = first["after_offsets"], first["late_offsets"]
    print(f"\n| model | horizon | before | right after ({a0}..{a1}) | / no change | late ({l0}..{l1}) | / no change | "
          "peak (offset per seed) | recovery vs no change (per seed) |\n|---|---|---|---|---|---|---|---|---|")
    rows = [(kind, [r["summary"]["model"] for k, r in runs.items() if k.rsplit("-", 1)[0] == kind]) for kind in kinds]
    for kind, mine in rows + [("static", [first["static"]])]:
        for h in mine[0]:
            s = [m[h] for m in mine]
            print(f"| {kind} | {h} | {cell([x['before'] for x in s])} | {cell([x['after'] for x in s])} | "
                  f"{cell([x['after'] / x['after_control'] for x in s], '.2f')} | {cell([x['late'] for x in s])} | "
                  f"{cell([x['late'] / x['late_control'] for x in s], '.2f')} | {cell([x['peak'] for x in s])} "
                  f"({', '.join(str(x['peak_offset']) for x in s)}) | {steps([x['recovery'] for x in s])} |")
    print(f"(RMSE pooled over the launch offsets from the change; recovery: the first offset from which the RMSE, "
          f"averaged over {first['smooth']} offsets, stays within {1 + first['tol']:.1f}x the no-change episodes' to "
          f"the window's end at {l1})")


def report(results: dict, kinds, keys, env: str) -> None:
    runs = results["runs"]
    if env in TABLE21:
        table21(runs, kinds, env)
    print("\n| model | RMSE@1 | RMSE@5 | RMSE@10 | thesis RMSE@10 |\n|---|---|---|---|---|")
    for kind in kinds:
        mine = [r for k, r in runs.items() if k.rsplit("-", 1)[0] == kind]
        cells = [f"{np.mean([r['rmse'][h] for r in mine]):.4f} ± {np.std([r['rmse'][h] for r in mine]):.4f}" for h in ("1", "5", "10")]
        t = THESIS.get(env, {}).get(kind)
        print(f"| {kind} | " + " | ".join(cells) + (f" | {t[0]:.3f} ± {t[1]:.3f} |" if t else " | - |"))
    static = next(iter(runs.values()))["static_rmse"]
    print(f"| static (last observation) | {static['1']:.4f} | {static['5']:.4f} | {static['10']:.4f} | - |")
    print("\ndiagnostics (SLDSDVBF.diagnostics over the filtered steps, mean over runs)")
    print("| model | measurement weight | KL z / step | KL s / step | s channel | alpha entropy |\n|---|---|---|---|---|---|")
    for kind in kinds:
        mine = [r["diagnostics"] for k, r in runs.items() if k.rsplit("-", 1)[0] == kind and "diagnostics" in r]
        if mine:
            cols = ("measurement_weight", "kl_z", "kl_s", "s_channel", "alpha_entropy")
            print(f"| {kind} | " + " | ".join(f"{np.mean([d[c] for d in mine]):.3f}" for c in cols) + " |")
    print("\nprobes (held-out training episodes; R² or F1 of a logistic or tree classifier, mean over runs; corr: best |r| of "
          "one dimension of s)")
    print("| model | quantity | from z / state | from s | from [z, s] | from observations | best s corr / event rate |\n"
          "|---|---|---|---|---|---|---|")
    for kind in kinds:
        mine = [r["probes"] for k, r in runs.items() if k.rsplit("-", 1)[0] == kind]
        velocities = [q for q in keys if q.startswith("velocity_")]
        if len(velocities) > 2:  # the thesis's figure: R² averaged over all agents and directions
            sc = [{name: np.mean([p[q]["scores"][name] for q in velocities]) for name in p[velocities[0]]["scores"]}
                  for p in mine]
            first = "z" if "z" in sc[0] else "state"
            print(f"| {kind} | velocities (mean of {len(velocities)}) | "
                  + " | ".join(f"{np.mean([s[n] for s in sc]):.2f}" if n in sc[0] else "-"
                               for n in (first, "s", "z,s", "observations")) + " | - |")
        for q in keys:
            sc = [p[q]["scores"] for p in mine]
            first = "z" if "z" in sc[0] else "state"

            def cell(name, sc=sc):
                return f"{np.mean([s[name] for s in sc]):.2f}" if name in sc[0] else "-"

            corr = [abs(p[q]["correlation"]["best"]) for p in mine if p[q].get("correlation", {}).get("part") == "s"]
            label = f"{q} (logistic)" if "tree_scores" in mine[0][q] else q
            rate = mine[0][q].get("event_rate", {}).get("test")  # F1 of always "event": 2 rate / (1 + rate)
            print(f"| {kind} | {label} | {cell(first)} | {cell('s')} | {cell('z,s')} | {cell('observations')} | "
                  + (f"{np.mean(corr):.2f} |" if corr else f"event rate {rate:.3f} |" if rate is not None else "- |"))
            if "tree_scores" in mine[0][q]:
                tree = [p[q]["tree_scores"] for p in mine]
                print(f"| {kind} | {q} (tree) | " + " | ".join(cell(n, tree) for n in (first, "s", "z,s", "observations")) + " | - |")


def table21(runs: dict, kinds, env: str) -> None:
    """Table 2.1's rows: MSE at 1, 5, 10 steps, mean ± std over the runs, the thesis's beside."""
    thesis = TABLE21[env]
    print("\n| model | MSE@1 | MSE@5 | MSE@10 | thesis MSE@1 | @5 | @10 |\n|---|---|---|---|---|---|---|")

    def row(name, mine, key):
        cells = [f"{np.mean([r[key][h] for r in mine]):.2e} ± {np.std([r[key][h] for r in mine]):.1e}" for h in ("1", "5", "10")]
        t = thesis.get(name)
        print(f"| {name} | " + " | ".join(cells) + (" | " + " | ".join(f"{v:.2e}" for v in t) if t else " | - | - | -") + " |")

    for kind in kinds:
        row(kind, [r for k, r in runs.items() if k.rsplit("-", 1)[0] == kind], "mse")
    row("static", list(runs.values())[:1], "static_mse")


if __name__ == "__main__":
    main()
