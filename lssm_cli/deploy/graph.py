"""One step of filter (and policy) as a pure torch function with explicit state, for export.

``StepGraph(observation, prev_action, belief) -> (output, new belief)`` and
``InitGraph(observation) -> (output, belief)`` are plain ``nn.Module``s of linear layers,
elementwise ops and matmuls (no ``nn.LSTM``: the LSTM cell of q_meas(s) is written out), no
random numbers (the noise-free filter and the policy's mean action), so that
``torch.onnx.export(dynamo=True)`` and ``torch.export`` turn them into small static graphs.

* ``observation`` (1, obs_size): the raw streams in robot-config order, goal streams
  included, each one step's ``RobotConfig.obs_shape`` flattened (oldest measurement first),
  in physical units; the graph applies the transforms (quaternion to 6D rotation, LiDARVel),
  clips and normalises to [-1, 1] (``Normaliser.flatten``).
* ``prev_action`` (1, act_dim): the action applied after the previous observation, in
  physical units (clipped to the limits and normalised inside, ``normalise_action``).
* ``belief`` (1, belief_size): ``[z, s, h, c, window, first]`` (``belief_layout``): the
  SLDS-DVBF state, the q_meas(s) LSTM state, the last ``prev_actions`` normalised actions the
  policy sees (eq. 3.14) and 1.0 until the first filter step (which takes its switching
  prior from the first-step network).
* output: the policy's mean action in physical units (an MBAC policy), or the filtered state
  [z, s] (a model: the filter alone).

``InitGraph`` is the initial-window phase for ``init_steps`` = 1 (the presets): z_1 = t(h),
h the mean of q(h | x_1), s = 0, and the LSTM's first step; ``StepGraph`` every step after.
The same equations as ``SLDSDVBF.filter_step(sample=False)`` and ``MBACRuntime.act``
(deterministic), in the fusion form of ``nn.fusion`` rather than the precision form; the
parity tests hold them equal.
"""

from __future__ import annotations

import copy

import numpy as np
import torch
from torch import Tensor, nn
from torch.nn import functional as F

from lssm_cli.config import transforms
from lssm_cli.config.robot import RobotConfig
from lssm_cli.control.mbac import MBACAgent
from lssm_cli.errors import UsageError
from lssm_cli.models.base import LatentModel
from lssm_cli.models.slds import MIN_VAR, SLDSDVBF

EXPORTABLE = "an SLDS-DVBF with a forward q_meas(s) and init_steps=1"
"""The models ``lssm export`` handles (RSSM and LSTM models are not exported)."""


def check_exportable(model: LatentModel) -> SLDSDVBF:
    """``model`` if it can be exported, else one line saying which models export."""
    if not isinstance(model, SLDSDVBF):
        raise UsageError(f"lssm export handles {EXPORTABLE}; this checkpoint holds a {model.name} model")
    if model.params.s_meas != "forward":
        raise UsageError(f"lssm export handles {EXPORTABLE}; this model's q_meas(s) is backward (it sees the future)")
    if model.params.init_steps != 1:
        raise UsageError(f"lssm export handles {EXPORTABLE}; this model has init_steps={model.params.init_steps}")
    return model


def observation_layout(robot: RobotConfig) -> list[dict]:
    """Each stream's place in the flat raw ``observation``: name, offset, size, shape."""
    out, offset = [], 0
    for s in robot.streams:
        shape = robot.obs_shape(s)
        size = int(np.prod(shape))
        out.append({"name": s.name, "offset": offset, "size": size, "shape": list(shape), "goal": s.goal})
        offset += size
    return out


def belief_layout(model: SLDSDVBF, prev_actions: int) -> list[dict]:
    """Segments of the flat belief: name, offset, size."""
    parts = [("z", model.z_dim), ("s", model.s_dim), ("h", model.params.lstm_hidden), ("c", model.params.lstm_hidden),
             ("window", prev_actions * model.act_dim), ("first", 1)]
    out, offset = [], 0
    for name, size in parts:
        out.append({"name": name, "offset": offset, "size": size})
        offset += size
    return out


def _quat_quadratic() -> tuple[np.ndarray, np.ndarray]:
    """(W (16, 9), b (9,)) with vec(R) = vec(q q^T) W / (q^T q) + b for the rotation matrix R
    (row-major) of a quaternion q = (x, y, z, w) of any norm (``rotations.quat_to_matrix``):
    every entry of R is a constant plus a quadratic form of the normalised q."""
    b = np.eye(3).reshape(9)
    w = np.zeros((4, 4, 9))
    x, y, z, s = range(4)
    def put(row, col, *terms):  # noqa: E306
        for coef, i, j in terms:
            w[i, j, 3 * row + col] += coef
    put(0, 0, (-2, y, y), (-2, z, z)); put(0, 1, (2, x, y), (-2, z, s)); put(0, 2, (2, x, z), (2, y, s))  # noqa: E702
    put(1, 0, (2, x, y), (2, z, s)); put(1, 1, (-2, x, x), (-2, z, z)); put(1, 2, (2, y, z), (-2, x, s))  # noqa: E702
    put(2, 0, (2, x, z), (-2, y, s)); put(2, 1, (2, y, z), (2, x, s)); put(2, 2, (-2, x, x), (-2, y, y))  # noqa: E702
    return w.reshape(16, 9), b


_ROT6D = [0, 3, 6, 1, 4, 7]
"""Entries of vec(R) (row-major) that make the 6D rotation: the first column, then the second."""


class ObservationNormaliser(nn.Module):
    """Raw flat observation (B, obs_size) -> normalised (x (B, obs_dim), g (B, goal_dim)),
    as ``Normaliser.flatten(goal=False)`` and ``(goal=True)``: the transforms per stream,
    then one clip and one affine map over all features. A rotation is a quadratic form of
    its quaternion (``_quat_quadratic``); a window transform is linear (LiDARVel: weighted
    means and least-squares slopes), one matrix taken from ``transforms.apply`` itself."""

    def __init__(self, robot: RobotConfig):
        super().__init__()
        w, b = _quat_quadratic()
        self.register_buffer("quat_w", torch.tensor(w, dtype=torch.float32))
        self.register_buffer("quat_b", torch.tensor(b, dtype=torch.float32))
        self.streams = []
        bounds: dict[bool, list] = {False: [], True: []}
        for i, (s, place) in enumerate(zip(robot.streams, observation_layout(robot))):
            n = robot.per_step(s)
            if s.transform in transforms.WINDOW_TRANSFORMS:
                basis = np.eye(place["size"]).reshape(place["size"], n, s.dim)
                self.register_buffer(f"window_{i}", torch.tensor(transforms.apply(s.transform, basis, s.period), dtype=torch.float32))
                reps = 1
            else:
                reps = n
            self.streams.append((i, place["offset"], place["size"], n, s.dim, s.transform, s.goal))
            lo, hi = np.array([r[0] for r in s.ranges]), np.array([r[1] for r in s.ranges])
            clip_lo, clip_hi = (lo, hi) if s.clip else (np.full_like(lo, -np.inf), np.full_like(hi, np.inf))
            bounds[s.goal].append(np.tile(np.stack([clip_lo, clip_hi, 2.0 / (hi - lo), -2.0 * lo / (hi - lo) - 1.0]), reps))
        for goal, name in ((False, "x"), (True, "g")):
            lo, hi, scale, offset = np.concatenate(bounds[goal], 1) if bounds[goal] else np.zeros((4, 0))
            for what, v in (("lo", lo), ("hi", hi), ("scale", scale), ("offset", offset)):
                self.register_buffer(f"{name}_{what}", torch.tensor(v, dtype=torch.float32))

    def rotation(self, q: Tensor) -> Tensor:
        """vec(R) (..., 9), row-major, of quaternions (..., 4) in (x, y, z, w) order."""
        outer = (q.unsqueeze(-1) * q.unsqueeze(-2)).flatten(-2)
        return outer @ self.quat_w / (q * q).sum(-1, keepdim=True) + self.quat_b

    def features(self, transform: str | None, v: Tensor) -> Tensor:
        """``transforms.apply`` of one measurement per row (B, dim) -> (B, feature_dim)."""
        if transform is None:
            return v
        if transform in ("quat_xyzw_to_rot6d", "quat_wxyz_to_rot6d"):
            q = v if transform == "quat_xyzw_to_rot6d" else torch.cat([v[..., 1:], v[..., :1]], -1)
            return self.rotation(q)[..., _ROT6D]
        r = self.rotation(v[..., 3:])
        p = v[..., :3]
        if transform == "pose_xyzw_to_body_pos_rot6d":  # R^T p
            p = (r.unflatten(-1, (3, 3)) * p.unsqueeze(-1)).sum(-2)
        return torch.cat([p, r[..., _ROT6D]], -1)

    def forward(self, obs: Tensor) -> tuple[Tensor, Tensor]:
        parts: dict[bool, list[Tensor]] = {False: [], True: []}
        b = obs.shape[0]
        for i, offset, size, n, dim, transform, goal in self.streams:
            v = obs[:, offset : offset + size]
            if transform in transforms.WINDOW_TRANSFORMS:
                f = v @ getattr(self, f"window_{i}")
            elif transform is None:
                f = v
            else:
                f = self.features(transform, v if n == 1 else v.reshape(b, n, dim)).reshape(b, -1)
            parts[goal].append(f)
        out = []
        for goal, name in ((False, "x"), (True, "g")):
            if not parts[goal]:
                out.append(obs.new_zeros(b, 0))
                continue
            f = torch.cat(parts[goal], -1) if len(parts[goal]) > 1 else parts[goal][0]
            f = torch.minimum(torch.maximum(f, getattr(self, f"{name}_lo")), getattr(self, f"{name}_hi"))
            out.append(f * getattr(self, f"{name}_scale") + getattr(self, f"{name}_offset"))
        return out[0], out[1]


class ActionScale(nn.Module):
    """Physical actions <-> [-1, 1] (``Normaliser.normalise_action`` / ``denormalise_action``)."""

    def __init__(self, robot: RobotConfig):
        super().__init__()
        self.register_buffer("low", torch.tensor(robot.action_low, dtype=torch.float32))
        self.register_buffer("high", torch.tensor(robot.action_high, dtype=torch.float32))

    def normalise(self, u: Tensor) -> Tensor:
        u = torch.minimum(torch.maximum(u, self.low), self.high)
        return 2.0 * (u - self.low) / (self.high - self.low) - 1.0

    def denormalise(self, x: Tensor) -> Tensor:
        return self.low + (x + 1.0) * 0.5 * (self.high - self.low)


class SLDSStep(nn.Module):
    """The noise-free online filter of an SLDS-DVBF (section 2.3.2) from explicit state."""

    NETS = ("q_meas", "s_lstm", "s_meas_head", "s_trans", "s_first", "q_init", "t_init")
    """The model's networks one filter step uses (not the decoder and reward heads)."""

    def __init__(self, model: SLDSDVBF):
        super().__init__()
        check_exportable(model)
        for name in self.NETS + (() if model.concrete else ("mix",)):
            setattr(self, name, getattr(model, name))
        self.z_dim, self.s_dim, self.m = model.z_dim, model.s_dim, model.m
        self.act_dim, self.lstm_hidden = model.act_dim, model.params.lstm_hidden
        self.concrete, self.sigmoid_mix = model.concrete, model.params.mixing == "sigmoid"
        self.t_post = float(model.temperatures()[1])
        with torch.no_grad():
            w_sys, _ = model.system_weights()
            self.register_buffer("w_sys", w_sys.detach().clone())  # [A_i | B_i] of all systems (eq. 2.4)
            self.register_buffer("q_inf", model.log_q_inf.detach().exp())

    def measure(self, x: Tensor, u_prev: Tensor, h: Tensor, c: Tensor):
        """q_meas(z_t | x_t) (mean, var), the q_meas(s) head's raw output and the LSTM
        cell (gates i, f, g, o as ``nn.LSTM``) from linear layers."""
        feats = self.q_meas.features(x)
        raw = self.q_meas.out(feats)
        lstm = self.s_lstm
        gates = F.linear(torch.cat([feats, u_prev], -1), lstm.weight_ih_l0, lstm.bias_ih_l0) + F.linear(h, lstm.weight_hh_l0, lstm.bias_hh_l0)
        i, f, g, o = gates.chunk(4, -1)
        c = torch.sigmoid(f) * c + torch.sigmoid(i) * torch.tanh(g)
        h = torch.sigmoid(o) * torch.tanh(c)
        return raw[:, : self.z_dim], F.softplus(raw[:, self.z_dim :]) + MIN_VAR, self.s_meas_head(h), h, c

    def initial(self, x: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """z_1 = t(h), h the mean of q(h | x_1); the LSTM state after x_1 (u_0 = 0)."""
        z = self.t_init(self.q_init(x)[:, : self.z_dim])
        zero = x.new_zeros(x.shape[0], self.lstm_hidden)
        *_, h, c = self.measure(x, x.new_zeros(x.shape[0], self.act_dim), zero, zero)
        return z, h, c

    def forward(self, x: Tensor, u: Tensor, z: Tensor, s: Tensor, h: Tensor, c: Tensor, first: Tensor):
        """One step t >= 2 (``fuse_step``): s_t (eq. 2.5 or Gaussian fusion), then z_t by
        fusion of q_meas(z_t) and q_trans(z_t | z_{t-1}, s_t, u_{t-1}). ``first`` (B, 1) is
        1 where the switching prior comes from the first-step network."""
        z_mean, z_var, s_raw, h, c = self.measure(x, u, h, c)
        prior = torch.where(first > 0.5, self.s_first(torch.cat([z, u], -1)), self.s_trans(torch.cat([z, s, u], -1)))
        if self.concrete:
            a_meas, gate = s_raw.chunk(2, -1)
            logits = a_meas + torch.sigmoid(gate) * (prior - a_meas)
            s = torch.softmax(logits / self.t_post, -1)
            alpha = s
        else:
            sd = self.s_dim
            m_p, v_p = prior[:, :sd], F.softplus(prior[:, sd:]) + MIN_VAR
            m_q, v_q = s_raw[:, :sd], F.softplus(s_raw[:, sd:]) + MIN_VAR
            s = (m_p * v_q + m_q * v_p) / (v_q + v_p)
            logits = self.mix(s)
            alpha = torch.sigmoid(logits) if self.sigmoid_mix else torch.softmax(logits, -1)
        each = (torch.cat([z, u], -1) @ self.w_sys).reshape(-1, self.m, self.z_dim)
        mean = (alpha.unsqueeze(1) @ each).squeeze(1)
        var = alpha @ self.q_inf
        z = (mean * z_var + z_mean * var) / (z_var + var)
        return z, s, h, c


class _Graph(nn.Module):
    """What ``InitGraph`` and ``StepGraph`` share: normalisation, the filter, the policy."""

    def __init__(self, robot: RobotConfig, model: SLDSDVBF, agent: MBACAgent | None):
        super().__init__()
        self.obs = ObservationNormaliser(robot)
        self.actions = ActionScale(robot)
        self.filter = SLDSStep(model)
        self.policy = agent.policy.net if agent is not None else None  # not the agent: no value networks in the graph
        self.prev_actions = agent.prev_actions if agent is not None else 0
        self.command_action = agent.command_action if agent is not None else None  # a method: the agent stays out
        self.layout = {p["name"]: (p["offset"], p["size"]) for p in belief_layout(model, self.prev_actions)}
        self.belief_size = sum(size for _, size in self.layout.values())

    def output(self, z: Tensor, s: Tensor, g: Tensor, window: Tensor, u_last: Tensor) -> Tensor:
        """The policy's mean action (physical units) on [z, s] and [g, window] (``MBACAgent.act``
        with ``sample=False``), or the state [z, s] without a policy."""
        state = torch.cat([z, s], -1)
        if self.policy is None:
            return state
        mean, _ = self.policy(torch.cat([state, g, window], -1)).chunk(2, -1)  # ``Policy.dist`` on ``condition``
        return self.actions.denormalise(self.command_action(torch.tanh(mean), u_last))

    def split(self, belief: Tensor) -> list[Tensor]:
        return [belief[:, o : o + n] for o, n in self.layout.values()]


class InitGraph(_Graph):
    """observation x_1 -> (output, belief): the initial-window phase (init_steps = 1)."""

    def forward(self, observation: Tensor) -> tuple[Tensor, Tensor]:
        x, g = self.obs(observation)
        z, h, c = self.filter.initial(x)
        b = observation.shape[0]
        s = z.new_zeros(b, self.filter.s_dim)
        window = z.new_zeros(b, self.prev_actions * self.filter.act_dim)
        out = self.output(z, s, g, window, z.new_zeros(b, self.filter.act_dim))
        return out, torch.cat([z, s, h, c, window, z.new_ones(b, 1)], -1)


class StepGraph(_Graph):
    """(observation x_t, prev_action u_{t-1}, belief) -> (output, belief) for t >= 2."""

    def forward(self, observation: Tensor, prev_action: Tensor, belief: Tensor) -> tuple[Tensor, Tensor]:
        x, g = self.obs(observation)
        u = self.actions.normalise(prev_action)
        z, s, h, c, window, first = self.split(belief)
        z, s, h, c = self.filter(x, u, z, s, h, c, first)
        if self.prev_actions:
            window = torch.cat([window[:, u.shape[-1] :], u], -1)  # ``MBACAgent.shift``
        out = self.output(z, s, g, window, u)
        return out, torch.cat([z, s, h, c, window, torch.zeros_like(first)], -1)


def build_graphs(robot: RobotConfig, model: LatentModel, agent: MBACAgent | None = None) -> tuple[InitGraph, StepGraph]:
    """The init and step graphs of a policy (``agent``, its model ``model``) or, without
    ``agent``, of the filter alone: on copies of the networks (a snapshot; eval mode,
    gradients off), so the caller's modules stay as they are."""
    check_exportable(model)
    if agent is not None:
        agent = copy.deepcopy(agent)
        model = agent.model
    else:
        model = copy.deepcopy(model)
    graphs = InitGraph(robot, model, agent), StepGraph(robot, model, agent)
    for g in graphs:
        g.eval().requires_grad_(False)
    return graphs
