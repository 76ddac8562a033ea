"""DVBF-Fusion is the SLDS-DVBF with one base system, and it does not switch."""

import json

import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from lssm_cli.cli.main import app
from lssm_cli.models import model_class
from lssm_cli.models.base import Batch
from lssm_cli.models.deploy import FastFilter
from lssm_cli.models.slds import SLDSDVBF, DVBFFusion, FusionParams, SLDSParams

OBS, ACT, GOAL = 5, 2, 0


def _batch(b=4, t=12):
    g = torch.Generator().manual_seed(1)
    return Batch(torch.randn(b, t, OBS, generator=g), torch.rand(b, t, ACT, generator=g) * 2 - 1,
                 -torch.rand(b, t, generator=g), torch.zeros(b, t, GOAL))


def _pair(**over):
    """A DVBF-Fusion and an SLDS-DVBF of the same settings with M = 1, the same weights."""
    torch.manual_seed(0)
    fusion = DVBFFusion(FusionParams(**{**DVBFFusion.presets["small"], **over}), OBS, ACT, GOAL)
    slds = SLDSDVBF(SLDSParams(**fusion.params.model_dump()), OBS, ACT, GOAL)
    slds.load_state_dict(fusion.state_dict())
    return fusion, slds


@pytest.mark.parametrize("fused", [True, False])
def test_dvbf_fusion_equals_the_slds_dvbf_with_one_base_system(fused, one_thread):
    fusion, slds = _pair(fused=fused)
    assert model_class("dvbf-fusion") is DVBFFusion and slds.params.num_systems == 1 and fusion.m == 1
    b = _batch()
    torch.manual_seed(3)
    loss_f, parts_f = fusion.loss(b, step=5)
    torch.manual_seed(3)
    loss_s, parts_s = slds.loss(b, step=5)
    assert float(loss_f.detach()) == float(loss_s.detach()) and parts_f == parts_s
    torch.testing.assert_close(fusion.filter(b.x, b.u), slds.filter(b.x, b.u), rtol=0, atol=0)
    torch.testing.assert_close(fusion.predict(fusion.filter(b.x, b.u)[:, -1], b.u, sample=False)[0],
                               slds.predict(slds.filter(b.x, b.u)[:, -1], b.u, sample=False)[0], rtol=0, atol=0)


def _z_after_scrambling_s(model) -> tuple[torch.Tensor, torch.Tensor]:
    b = _batch()
    with torch.no_grad():
        before = model.filter(b.x, b.u)[..., : model.z_dim].clone()
        for net in (model.s_lstm, model.s_meas_head, model.s_trans, model.s_first):
            for w in net.parameters():
                w.add_(torch.randn_like(w))
        return before, model.filter(b.x, b.u)[..., : model.z_dim]


def test_dvbf_fusion_does_not_switch(one_thread):
    fusion, _ = _pair()
    before, after = _z_after_scrambling_s(fusion)
    torch.testing.assert_close(before, after, rtol=0, atol=0)  # the switching networks do not reach z
    torch.manual_seed(0)
    slds = SLDSDVBF(SLDSParams(**SLDSDVBF.presets["small"]), OBS, ACT, GOAL)  # M = 4: they do
    before, after = _z_after_scrambling_s(slds)
    assert float((before - after).abs().max()) > 1e-3


def test_dvbf_fusion_refuses_more_systems_and_deploys_through_the_fast_filter():
    with pytest.raises(Exception, match="num_systems"):
        FusionParams(num_systems=2)
    fusion, _ = _pair()
    fusion.eval()
    b = _batch(b=1, t=8)
    with torch.no_grad():
        ref = fusion.filter(b.x, b.u)[0].numpy()
    f = FastFilter.from_model(fusion)
    f.reset()
    fast = np.stack([f.step(b.u[0, t - 1].numpy() if t else None, b.x[0, t].numpy()) for t in range(8)])
    np.testing.assert_allclose(fast, ref, atol=1e-5, rtol=1e-5)


def test_fit_model_dvbf_fusion(tmp_path, write_dataset):
    data = write_dataset(tmp_path / "d.h5", episodes=4)
    ckpt = tmp_path / "f.ckpt"
    runner = CliRunner()
    r = runner.invoke(app, ["fit-model", str(data), "--model", "dvbf-fusion", "--out", str(ckpt), "--steps", "4", "-q"])
    assert r.exit_code == 0, r.output
    r = runner.invoke(app, ["evaluate", str(ckpt), "--data", str(data), "--filter-steps", "5", "--horizons", "1", "--samples", "2", "--json"])
    assert r.exit_code == 0, r.output
    assert json.loads(r.stdout)["model_kind"] == "dvbf-fusion"
    r = runner.invoke(app, ["fit-model", str(data), "--model", "dvbf-fusion", "--set", "model.num_systems=2", "--out", str(tmp_path / "g.ckpt"), "--steps", "1"])
    assert r.exit_code == 2 and "num_systems" in r.output
