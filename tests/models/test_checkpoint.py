import json
import os
from pathlib import Path

import numpy as np
import pytest
import torch
from pydantic import ValidationError

from lssm_cli.models.checkpoint import (
    FORMAT_VERSION,
    CheckpointError,
    CheckpointKindError,
    MBACPolicyMeta,
    ModelDims,
    ModelMeta,
    SACPolicyMeta,
    read_checkpoint,
    save_checkpoint,
)
from lssm_cli.models.train import FitConfig, fit, load_model

torch.set_num_threads(1)


class _Evil:
    def __init__(self, target):
        self.target = target

    def __reduce__(self):
        return (os.system, (f"touch {self.target}",))


def test_malicious_pickle_is_refused(tmp_path):
    target = tmp_path / "pwned"
    path = tmp_path / "evil.ckpt"
    torch.save({"meta": json.dumps({"format": "lssm-model", "format_version": 1}), "model": _Evil(target)}, path)
    with pytest.raises(CheckpointError, match="refused to load"):
        read_checkpoint(path)
    assert not target.exists()


def _model_meta(robot, **over) -> ModelMeta:
    return ModelMeta(model="slds-dvbf", fit_config={}, dims=ModelDims(obs=2, act=2, goal=0, state=2), step=0, seed=0,
                     robot_config=json.loads(robot.to_json()), **over)


def test_not_a_checkpoint_and_newer_version(tmp_path, panda_config):
    p = tmp_path / "x.ckpt"
    p.write_bytes(b"garbage")
    with pytest.raises(CheckpointError, match="not an lssm checkpoint"):
        read_checkpoint(p)
    model = torch.nn.Linear(2, 2)
    save_checkpoint(p, _model_meta(panda_config), model)
    blob = torch.load(p, weights_only=True)
    meta = json.loads(blob["meta"])
    meta["format_version"] = 99
    blob["meta"] = json.dumps(meta)
    torch.save(blob, p)
    with pytest.raises(CheckpointError, match="newer than this lssm reads"):
        read_checkpoint(p)
    with pytest.raises(CheckpointError, match="no such checkpoint"):
        read_checkpoint(tmp_path / "missing.ckpt")


V1 = Path(__file__).parent / "data"
"""Metadata of checkpoints written by lssm 0.1.0 in format version 1 (a 2-step point-mass
fit-model, fit-policy and SAC run), as they were stored."""


def _old_checkpoint(path: Path, kind: str, weights=None) -> Path:
    """A checkpoint file as format version 1 wrote it, with the recorded v1 metadata."""
    torch.save({"meta": (V1 / f"v1-{kind}.json").read_text(), "model": weights or {}, "optimizer": None,
                "rng": torch.get_rng_state()}, path)
    return path


@pytest.mark.parametrize("kind, typ", [("model", ModelMeta), ("mbac-policy", MBACPolicyMeta), ("sac-policy", SACPolicyMeta)])
def test_version_1_checkpoints_are_read_in_the_current_layout(tmp_path, kind, typ):
    ck = read_checkpoint(_old_checkpoint(tmp_path / "old.ckpt", kind), kind=kind)
    meta = ck.meta
    assert type(meta) is typ and meta.kind == kind and meta.format_version == 1 < FORMAT_VERSION
    assert meta.robot.name == "point-mass" and meta.seed == 0
    if kind != "model":  # v1 sac-policy checkpoints named it "env"
        assert meta.env_id == "lssm/PointMass-v0"
    if kind == "sac-policy":
        assert meta.actor.obs_dim == 6 and meta.actor.class_ == "stable_baselines3.sac.policies.Actor"
        assert "env" not in meta.model_dump()


def test_a_checkpoint_of_another_kind_is_refused_in_one_line(tmp_path):
    for kind, wanted, what in [("mbac-policy", "model", "a model"), ("model", "mbac-policy", "an MBAC policy"),
                               ("model", ("mbac-policy", "sac-policy"), "a policy"), ("sac-policy", "mbac-policy", "an MBAC policy")]:
        path = _old_checkpoint(tmp_path / "m.ckpt", kind)
        with pytest.raises(CheckpointKindError) as e:
            read_checkpoint(path, kind=wanted)
        assert str(e.value) == f"{path}: holds a {kind} checkpoint, not {what}"
        assert e.value.exit_code == 2
        assert read_checkpoint(path).expect(kind).meta.kind == kind
        with pytest.raises(CheckpointKindError, match=f"not {what}"):
            read_checkpoint(path).expect(wanted)


@pytest.mark.filterwarnings("ignore:Pydantic serializer warnings")
def test_metadata_is_typed_on_both_sides(tmp_path, panda_config):
    p = tmp_path / "m.ckpt"
    model = torch.nn.Linear(2, 2)
    save_checkpoint(p, _model_meta(panda_config, val={"elbo": float("nan")}), model)
    meta = read_checkpoint(p).meta
    assert isinstance(meta, ModelMeta) and meta.format_version == FORMAT_VERSION and meta.saved_at and meta.torch_version
    assert np.isnan(meta.val["elbo"])  # NaN survives as in version 1 (not turned into null)
    with pytest.raises(ValidationError):  # a typo while building the metadata is caught before writing
        save_checkpoint(p, _model_meta(panda_config).model_copy(update={"step": "3"}), model)
    with pytest.raises(ValidationError):
        ModelMeta(**_model_meta(panda_config).model_dump(), stepp=3)
    blob = torch.load(p, weights_only=True)
    raw = json.loads(blob["meta"])
    for change, message in [({"unknown": 1}, "unexpected key 'unknown'"), ({"kind": "explorer"}, "unknown checkpoint kind 'explorer'"),
                            ({"dims": {**raw["dims"], "obs": 2.5}}, "'dims.obs' is not a JSON int"),
                            ({"robot_config": {**raw["robot_config"], "control_period": 0}}, "robot_config: control_period"),
                            ({"format_version": "2"}, "no 'format_version'"), ({"format_version": 0}, "format version 0 never existed")]:
        torch.save({**blob, "meta": json.dumps({**raw, **change})}, p)
        with pytest.raises(CheckpointError) as e:
            read_checkpoint(p)
        assert message in str(e.value) and "\n" not in str(e.value)


@pytest.fixture
def tiny_dataset(tmp_path, write_dataset):
    return write_dataset(tmp_path / "d.h5", episodes=6, env_id="e")


@pytest.mark.parametrize("kind", ["slds-dvbf", "rssm", "lstm"])
def test_fit_save_load_round_trip(tmp_path, tiny_dataset, kind):
    out = tmp_path / "m.ckpt"
    cfg = FitConfig(model=kind, train={"log_every": 5, "checkpoint_every": 5})
    r = fit([tiny_dataset], out, cfg, steps=10, seed=0)
    assert r.steps == 10 and r.train_episodes == 5 and r.val_episodes == 1
    model, meta = load_model(out)
    assert meta.step == 10 and meta.model == kind and meta.robot.name == "panda-sim"
    lines = [json.loads(x) for x in (tmp_path / "metrics.jsonl").read_text().splitlines()]
    assert [x["step"] for x in lines] == [5, 10] and "val_elbo" in lines[-1]
    # resuming to the same total is a no-op that keeps the weights
    r2 = fit([tiny_dataset], out, FitConfig(), steps=10, resume=True)
    assert r2.start_step == 10
    again, _ = load_model(out)
    for a, b in zip(model.state_dict().values(), again.state_dict().values()):
        torch.testing.assert_close(a, b)


def test_resume_continues_where_an_uninterrupted_run_would_be(tmp_path, tiny_dataset):
    cfg = FitConfig(train={"log_every": 5, "checkpoint_every": 5})
    full = tmp_path / "full" / "m.ckpt"
    part = tmp_path / "part" / "m.ckpt"
    full.parent.mkdir()
    part.parent.mkdir()
    fit([tiny_dataset], full, cfg, steps=12, seed=3)
    fit([tiny_dataset], part, cfg, steps=6, seed=3)
    fit([tiny_dataset], part, cfg, steps=12, resume=True)
    a, _ = load_model(full)
    b, _ = load_model(part)
    for (k, x), y in zip(a.state_dict().items(), b.state_dict().values()):
        torch.testing.assert_close(x, y, msg=k)


def test_a_resumed_fit_logs_each_step_once(tmp_path, tiny_dataset):
    """Killed after logging steps past its last checkpoint, a fit resumed from that
    checkpoint logs those steps again: metrics.jsonl keeps the new records only."""
    cfg = FitConfig(train={"log_every": 2, "checkpoint_every": 5})
    out = tmp_path / "m.ckpt"

    def kill_at_9(step, metrics):
        if step == 9:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        fit([tiny_dataset], out, cfg, steps=20, seed=0, on_step=kill_at_9)
    assert read_checkpoint(out).meta.step == 5
    log = tmp_path / "metrics.jsonl"
    assert [json.loads(x)["step"] for x in log.read_text().splitlines()] == [2, 4, 6, 8]
    with open(log, "a") as f:  # another checkpoint's records in the same folder stay
        f.write(json.dumps({"checkpoint": "other.ckpt", "step": 8}) + "\n")
    fit([tiny_dataset], out, cfg, steps=10, resume=True)
    records = [json.loads(x) for x in log.read_text().splitlines()]
    assert [(r["checkpoint"], r["step"]) for r in records] == [
        ("m.ckpt", 2), ("m.ckpt", 4), ("other.ckpt", 8), ("m.ckpt", 6), ("m.ckpt", 8), ("m.ckpt", 10)]
    assert not list(tmp_path.glob(".m.ckpt.lock"))


def test_damaged_metadata_and_mismatched_weights_are_one_line_errors(tmp_path, tiny_dataset):
    out = tmp_path / "m.ckpt"
    fit([tiny_dataset], out, FitConfig(), steps=1)
    blob = torch.load(out, weights_only=True)
    meta = json.loads(blob["meta"])
    for key in ("step", "fit_config", "dims"):
        torch.save({**blob, "meta": json.dumps({k: v for k, v in meta.items() if k != key})}, tmp_path / "x.ckpt")
        with pytest.raises(CheckpointError, match=f"damaged checkpoint metadata: no '{key}'"):
            load_model(tmp_path / "x.ckpt")
    torch.save({**blob, "meta": json.dumps({**meta, "step": "ten"})}, tmp_path / "x.ckpt")
    with pytest.raises(CheckpointError, match="'step' is not a JSON int"):
        read_checkpoint(tmp_path / "x.ckpt")
    wide = {**meta, "params": None, "fit_config": {**meta["fit_config"], "params": {"z_dim": 9}}}
    torch.save({**blob, "meta": json.dumps(wide)}, tmp_path / "x.ckpt")
    with pytest.raises(CheckpointError) as e:
        load_model(tmp_path / "x.ckpt")
    msg = str(e.value)
    assert "weights do not fit the model its metadata describes" in msg and "\n" not in msg and len(msg) < 400
    assert "where the model has" in msg and "more)" in msg


def test_validation_episodes_keep_their_side_when_the_dataset_grows(panda_config, make_episode):
    from lssm_cli.data.sequences import Sequences

    rng = np.random.default_rng(0)
    eps = [make_episode(panda_config, 5, rng) for _ in range(40)]
    for e, i in zip(eps, range(40)):
        e.rewards[:] = i  # tag each episode
    small = Sequences.from_episodes(panda_config, eps[:20])
    big = Sequences.from_episodes(panda_config, eps)
    _, val_small = small.split(0.2, seed=3)
    train_big, val_big = big.split(0.2, seed=3)
    ids_small = {int(r[0]) for r in val_small.r}
    ids_big = {int(r[0]) for r in val_big.r}
    assert ids_small and ids_small <= ids_big
    assert not ids_big & {int(r[0]) for r in train_big.r}


def test_a_buffer_extended_in_memory_equals_rereading_and_keeps_split_sides(tmp_path, panda_config, make_episode):
    from lssm_cli.data import DatasetWriter
    from lssm_cli.data.sequences import Sequences

    rng = np.random.default_rng(0)
    path = tmp_path / "d.h5"
    with DatasetWriter(path, robot_config=panda_config, env_id="lssm/PandaReach-v0", policy="random") as w:
        for _ in range(6):
            w.add(make_episode(panda_config, 5, rng))
    seqs = Sequences.from_datasets([path])
    with DatasetWriter(path, robot_config=panda_config, env_id="lssm/PandaReach-v0", policy="random", mode="append") as w:
        for _ in range(30):
            w.add(make_episode(panda_config, 4, rng))
    assert seqs.extend_from(path) == 30 and seqs.extend_from(path) == 0
    again = Sequences.from_datasets([path])
    assert seqs.ids == list(range(36))
    for a, b in zip(seqs.x + seqs.u, again.x + again.u):
        np.testing.assert_array_equal(a, b)
    # a replay buffer of the latest 41 steps: the last ten 4-step episodes (40 steps)
    buffer = seqs.latest(41)
    assert buffer.ids == list(range(26, 36)) and buffer.num_steps == 40
    assert seqs.latest(1).ids == [35]  # at least one episode
    # episodes keep their train/validation side inside the buffer
    _, val_all = seqs.split(0.3, seed=2)
    _, val_buf = buffer.split(0.3, seed=2)
    assert set(val_buf.ids) == set(val_all.ids) & set(buffer.ids)


def test_windows_carry_the_action_before_them(panda_config, make_episode):
    from lssm_cli.data.sequences import Sequences

    rng = np.random.default_rng(0)
    data = Sequences.from_episodes(panda_config, [make_episode(panda_config, 9, rng) for _ in range(3)])
    batch = data.sample(np.random.default_rng(1), 32, 4)
    for b in range(32):  # find each window in its episode
        e = next(i for i, u in enumerate(data.u) for s in range(len(u) - 3)
                 if np.array_equal(u[s : s + 4], batch.u[b].numpy()))
        s = next(s for s in range(len(data.u[e]) - 3) if np.array_equal(data.u[e][s : s + 4], batch.u[b].numpy()))
        before = data.u[e][s - 1] if s > 0 else np.zeros(7, np.float32)
        np.testing.assert_array_equal(batch.u_prev[b, 0].numpy(), before)
        np.testing.assert_array_equal(batch.u_prev[b, 1:].numpy(), batch.u[b, :-1].numpy())
