"""Network building blocks (appendix A.1.2): residual MLPs with ReLU."""

from __future__ import annotations

import math
import os
from collections.abc import Callable

import torch
from torch import Tensor, nn

from lssm_cli.errors import UsageError

TRAINING_BYTES_PER_PARAMETER = 16
"""float32 weight, gradient and Adam's two moments."""


def physical_memory() -> int | None:
    """Bytes of RAM on this machine, None where the OS does not say."""
    try:
        return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    except (ValueError, OSError, AttributeError):
        return None


def check_fits_in_memory(build: Callable[[], nn.Module], what: str) -> int:
    """Build ``build()`` without allocating (on torch's meta device) and refuse, before any
    real allocation, one whose training state (``TRAINING_BYTES_PER_PARAMETER`` per
    parameter) exceeds this machine's RAM. Returns the parameter count (0 where the module
    cannot be built on the meta device: then nothing is checked)."""
    try:
        with torch.device("meta"):
            module = build()
    except (RuntimeError, NotImplementedError):
        return 0
    n = sum(p.numel() for p in module.parameters() if p.is_meta)
    memory = physical_memory()
    need = n * TRAINING_BYTES_PER_PARAMETER
    if memory is not None and need > memory:
        raise UsageError(f"{what} would need {need / 1e9:,.1f} GB to train ({n:,} parameters at "
                         f"{TRAINING_BYTES_PER_PARAMETER} bytes each); this machine has {memory / 1e9:,.1f} GB")
    return n


def adam(params, lr: float) -> torch.optim.Adam:
    """Adam (appendix A.1.2) with torch's multi-tensor step (``foreach``), which torch uses
    by default on GPUs but not on the CPU: the same arithmetic as its per-parameter loop, so
    the same weights bit for bit, in fewer calls (a small model's step: Adam 2.2 -> 1.5 ms).
    ``lssm_cli.models.trainer.restore`` keeps the choice when loading a checkpoint's state."""
    return torch.optim.Adam(params, lr=lr, foreach=True)


class ResBlock(nn.Module):
    """x + W2 relu(W1 relu(x)) (He et al., 2016)."""

    def __init__(self, width: int):
        super().__init__()
        self.fc1 = nn.Linear(width, width)
        self.fc2 = nn.Linear(width, width)

    def forward(self, x: Tensor) -> Tensor:
        return x + self.fc2(torch.relu(self.fc1(torch.relu(x))))


class ResMLP(nn.Module):
    """Linear in, ``blocks`` residual blocks of ``width``, ReLU, linear out."""

    def __init__(self, inp: int, out: int, width: int, blocks: int):
        super().__init__()
        self.inp = nn.Linear(inp, width)
        self.blocks = nn.Sequential(*(ResBlock(width) for _ in range(blocks)))
        self.out = nn.Linear(width, out)

    def features(self, x: Tensor) -> Tensor:
        """The last hidden layer (after ReLU), width ``width``."""
        return torch.relu(self.blocks(self.inp(x)))

    def head(self, pre: Tensor) -> Tensor:
        """The network from the first layer's output ``pre`` = inp(x) on."""
        return self.out(torch.relu(self.blocks(pre)))

    def forward(self, x: Tensor) -> Tensor:
        return self.out(self.features(x))


def gaussian_nll(x: Tensor, mean: Tensor, std: Tensor) -> Tensor:
    """-log N(x; mean, std^2), summed over the last axis."""
    return (0.5 * ((x - mean) / std) ** 2 + torch.log(std) + 0.5 * math.log(2 * math.pi)).sum(-1)


def kl_normal(mq: Tensor, vq: Tensor, mp: Tensor, vp: Tensor) -> Tensor:
    """KL(N(mq, vq) || N(mp, vp)) of diagonal Gaussians (variances), summed over the last axis."""
    return 0.5 * (torch.log(vp / vq) + (vq + (mq - mp) ** 2) / vp - 1.0).sum(-1)


def fusion(m_meas: Tensor, v_meas: Tensor, m_trans: Tensor, v_trans: Tensor) -> tuple[Tensor, Tensor]:
    """Normalised product of two diagonal Gaussians (section 2.3.2, Kalman-style update):

    mu_q = (mu_trans v_meas + mu_meas v_trans) / (v_meas + v_trans),
    v_q = v_meas v_trans / (v_meas + v_trans).
    """
    total = v_meas + v_trans
    return (m_trans * v_meas + m_meas * v_trans) / total, v_meas * v_trans / total


def fusion_precision(pm_meas: Tensor, p_meas: Tensor, m_trans: Tensor, v_trans: Tensor) -> tuple[Tensor, Tensor]:
    """``fusion`` with the measurement in precision form (pm = mean / var, p = 1 / var),
    which a filter computes once per sequence: v_q = 1 / (p_meas + 1 / v_trans),
    mu_q = v_q (pm_meas + mu_trans / v_trans)."""
    p_trans = v_trans.reciprocal()
    v_q = (p_meas + p_trans).reciprocal()
    return v_q * torch.addcmul(pm_meas, m_trans, p_trans), v_q
