"""A batch of training windows, the model interface's input (shapes in ``lssm_cli.models.base``):
x (B, T, obs_dim), u (B, T, act_dim), r (B, T), g (B, T, goal_dim), u_prev (B, T, act_dim)."""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor


@dataclass
class Batch:
    """A batch of training windows (see the module doc for shapes)."""

    x: Tensor
    u: Tensor
    r: Tensor
    g: Tensor
    u_prev: Tensor | None = None

    def __post_init__(self) -> None:
        if self.u_prev is None:  # windows that start their episodes
            self.u_prev = torch.cat([torch.zeros_like(self.u[:, :1]), self.u[:, :-1]], 1)

    def to(self, device: torch.device | str) -> "Batch":
        return Batch(*(t.to(device) for t in (self.x, self.u, self.r, self.g, self.u_prev)))

    def rows(self, rows: slice) -> "Batch":
        """The windows ``rows`` of the batch."""
        return Batch(*(t[rows] for t in (self.x, self.u, self.r, self.g, self.u_prev)))
