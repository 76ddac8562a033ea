"""Switching Deep Variational Bayes Filter (SLDS-DVBF), thesis chapter 2.

Generative model (eq. 2.3): z_t ~ N(A(s_t) z_{t-1} + B(s_t) u_{t-1}, Q(s_t)) with
A(s) = sum_i alpha_i(s) A_i and likewise B and Q (eq. 2.4); s_t ~ p(s_t | s_{t-1}, z_{t-1},
u_{t-1}), Concrete or Gaussian; x_t ~ p(x_t | z_t) (s does not enter the likelihood).

Inference (section 2.3.2): q(z_t) is the normalised product (``fusion``) of the inverse
measurement model q_meas(z_t | x_t) and q_trans(z_t | z_{t-1}, s_t, u_{t-1}), whose mean is
the generative transition mean (so reconstruction gradients reach A_i, B_i) and whose
variance Q_inf(s_t) is separate. Concrete switching: posterior logits
gamma * alpha_trans + (1 - gamma) * alpha_meas (eq. 2.5); Gaussian switching: the same fusion
as for z, mixing coefficients softmax(W s + b) (eq. 2.6) or sigmoid (appendix A.1.3).
q_meas(s) is an LSTM over the features of q_meas(z): forward in filter mode (needed for
control), optionally backward (smoothing). The first state comes from an auxiliary
h ~ q(h | x_{1:k}, u_{1:k-1}) with a standard normal prior, z_1 = t(h); the first switching
variable has its own prior network. Reward head p(r_t | z_t, u_t, u_{t-1}, g) with the gradient
stopped into z (eq. 3.6). Objective: the time-factorised ELBO (eq. 2.7), switching KL
scaled by beta.

State layout: [z, s]. A state with s == 0 (no switching variable yet, the first step) takes
its next switching variable from the first-step network.
"""

from __future__ import annotations

import math
from typing import Literal, NamedTuple

import torch
from pydantic import Field
from torch import Tensor, nn
from torch.distributions.relaxed_categorical import ExpRelaxedCategorical

from lssm_cli.config.presets import MODEL_PRESETS
from lssm_cli.errors import UsageError
from lssm_cli.models.base import Batch, Belief, LatentModel, ModelParams
from lssm_cli.models.nn import ResMLP, fusion_precision, gaussian_nll, kl_normal
from lssm_cli.models.native import fused_ops
from lssm_cli.models.slds_fused import FusedConfig, FusedRecursion, fused_filter

MIN_VAR = 1e-4


class SLDSParams(ModelParams):
    """Hyperparameters of the SLDS-DVBF (Table A.4, appendix A.1.2)."""

    z_dim: int = Field(64, ge=1, description="Dimension of the continuous latent state z.")
    s_dim: int = Field(64, ge=1, description="Dimension of Gaussian switching variables s (Concrete: s has num_systems entries).")
    num_systems: int = Field(64, ge=1, description="Number M of base linear systems (A_i, B_i, Q_i).")
    switching: Literal["concrete", "gaussian"] = Field("gaussian", description="Distribution of the switching variables.")
    mixing: Literal["softmax", "sigmoid"] = Field("softmax", description="Gaussian switching: alpha = softmax(W s + b) (eq. 2.6) or sigmoid (A.1.3).")
    hidden: int = Field(256, ge=1, description="Width of the residual MLPs.")
    blocks: int = Field(2, ge=0, description="Residual blocks of q_meas(z), the decoder and the initial network.")
    lstm_hidden: int = Field(256, ge=1, description="Hidden units of the LSTM of q_meas(s).")
    s_meas: Literal["forward", "backward"] = Field("forward", description="q_meas(s) LSTM direction: forward (filter, for control) or backward (smoothing).")
    init_steps: int = Field(1, ge=1, description="Observations the initial network q(h | x_{1:k}) sees; the online filter is exact from step k on.")
    temp_prior: float = Field(2.0, gt=0, description="Concrete prior temperature after annealing.")
    temp_posterior: float = Field(0.75, gt=0, description="Concrete posterior temperature after annealing.")
    temp_init: float = Field(5.0, gt=0, description="Concrete temperature at step 0, annealed exponentially towards the targets.")
    temp_anneal_steps: int = Field(100, ge=1, description="Training steps per annealing period.")
    temp_anneal_rate: float = Field(0.97, gt=0, le=1, description="Temperature factor per annealing period.")
    kl_samples: int = Field(10, ge=1, description="Monte Carlo samples of the Concrete KL.")
    beta: float = Field(0.1, ge=0, description="Scale of the switching KL (thesis 0.1).")
    fused: bool = Field(True, description="Batched filtering and training: run filter steps t >= 3 as one autograd node with a hand-written backward (slds_fused.py, its loops in C++ where a compiler is found; same values and gradients, faster); false: step by step with plain autograd.")


class _Consts(NamedTuple):
    """Per-window constants of the filter loop (``SLDSDVBF.window_constants``)."""

    wg_z: Tensor  # (z_dim, hidden): z columns of the first layer of g, transposed
    wg_s: Tensor  # (s_dim, hidden): s columns, transposed
    wg_u: Tensor  # (hidden, act_dim): u columns
    bg: Tensor  # (hidden,): its bias
    w_sys: Tensor  # (z_dim + act_dim, M z_dim): all [A_i | B_i] (``system_weights``)
    q_gen: Tensor  # (M, z_dim): generative base variances
    q_inf: Tensor  # (M, z_dim): inference base variances


class SLDSDVBF(LatentModel):
    """The SLDS-DVBF; see the module doc for the equations."""

    name = "slds-dvbf"
    Params = SLDSParams
    presets = MODEL_PRESETS["slds-dvbf"]

    def __init__(self, params: SLDSParams, obs_dim: int, act_dim: int, goal_dim: int):
        super().__init__(params, obs_dim, act_dim, goal_dim)
        p = params
        self.concrete = p.switching == "concrete"
        self.z_dim, self.m = p.z_dim, p.num_systems
        self.s_dim = p.num_systems if self.concrete else p.s_dim
        sw_out = self.m if self.concrete else 2 * self.s_dim
        # q_meas(z_t | x_t); its last hidden layer also feeds the LSTM of q_meas(s_t)
        self.q_meas = ResMLP(obs_dim, 2 * p.z_dim, p.hidden, p.blocks)
        self.s_lstm = nn.LSTM(p.hidden + act_dim, p.lstm_hidden, batch_first=True)
        self.s_meas_head = nn.Linear(p.lstm_hidden, 2 * self.m if self.concrete else 2 * self.s_dim)
        # switching transition g(z_{t-1}, s_{t-1}, u_{t-1}) and its first-step replacement
        self.s_trans = ResMLP(p.z_dim + self.s_dim + act_dim, sw_out, p.hidden, 1)
        self.s_first = ResMLP(p.z_dim + act_dim, sw_out, p.hidden, 1)
        if not self.concrete:
            self.mix = nn.Linear(self.s_dim, self.m)  # eq. 2.6
        # base systems (eq. 2.4); A_i start at the identity scaled so the mix is ~identity
        scale = 1.0 if (self.concrete or p.mixing == "softmax") else 2.0 / self.m
        self.A = nn.Parameter(scale * torch.eye(p.z_dim).repeat(self.m, 1, 1) + 0.01 * torch.randn(self.m, p.z_dim, p.z_dim))
        self.B = nn.Parameter(0.1 * torch.randn(self.m, p.z_dim, act_dim) / math.sqrt(max(act_dim, 1)))
        self.log_q_gen = nn.Parameter(torch.full((self.m, p.z_dim), math.log(0.01)))
        self.log_q_inf = nn.Parameter(torch.full((self.m, p.z_dim), math.log(0.01)))
        # initial state: h ~ q(h | x_{1:k}, u_{1:k-1}), z_1 = t(h)
        k = p.init_steps
        self.q_init = ResMLP(k * obs_dim + (k - 1) * act_dim, 2 * p.z_dim, p.hidden, p.blocks)
        self.t_init = ResMLP(p.z_dim, p.z_dim, p.hidden, 1)
        # likelihood and reward heads
        self.decoder = ResMLP(p.z_dim, obs_dim, p.hidden, p.blocks)
        self.log_std_x = nn.Parameter(torch.full((obs_dim,), math.log(0.1)))
        self.reward_head = ResMLP(p.z_dim + 2 * act_dim + goal_dim, 1, p.hidden, 1)
        self.log_std_r = nn.Parameter(torch.zeros(()))
        self.register_buffer("train_step", torch.zeros((), dtype=torch.long))

    # -- bookkeeping -------------------------------------------------------------------
    @property
    def state_dim(self) -> int:
        return self.z_dim + self.s_dim

    def state_parts(self) -> dict[str, slice]:
        """z, s and [z, s], the read-outs of thesis 2.4.1 and figure 2.10."""
        return {"z": slice(0, self.z_dim), "s": slice(self.z_dim, self.state_dim), "z,s": slice(0, self.state_dim)}

    def warm_up(self) -> None:
        """Build (or load) the native loops of the fused recursion."""
        if self.params.fused:
            fused_ops()

    def temperatures(self) -> tuple[float, float]:
        """(prior, posterior) Concrete temperatures at the current training step:
        max(target, temp_init * rate^(step / anneal_steps))."""
        p = self.params
        decay = p.temp_init * p.temp_anneal_rate ** (int(self.train_step) / p.temp_anneal_steps)
        return max(p.temp_prior, decay), max(p.temp_posterior, decay)

    def split(self, state: Tensor) -> tuple[Tensor, Tensor]:
        return state[..., : self.z_dim], state[..., self.z_dim :]

    @staticmethod
    def _var(raw: Tensor) -> Tensor:
        return nn.functional.softplus(raw) + MIN_VAR

    # -- pieces of the model -----------------------------------------------------------
    def alpha(self, s: Tensor) -> Tensor:
        """Mixing coefficients of the base systems (B, M): s itself for Concrete, else eq. 2.6."""
        if self.concrete:
            return s
        logits = self.mix(s)
        return torch.softmax(logits, -1) if self.params.mixing == "softmax" else torch.sigmoid(logits)

    def system_weights(self) -> tuple[Tensor, Tensor]:
        """All [A_i | B_i] as one (z_dim + act_dim, M * z_dim) matrix and the base variances
        [Q_gen,i | Q_inf,i] (M, 2 z_dim)."""
        w = torch.cat([self.A, self.B], 2).permute(2, 0, 1).reshape(self.z_dim + self.act_dim, self.m * self.z_dim)
        return w, torch.cat([self.log_q_gen, self.log_q_inf], 1).exp()

    def window_constants(self) -> "_Consts":
        """What the filter loop needs of the parameters, computed once per window: the z and s
        columns of the first layer of g(z, s, u) (transposed), all [A_i | B_i] and the base
        variances."""
        w, q = self.system_weights()
        zs = self.z_dim + self.s_dim
        w_g = self.s_trans.inp.weight
        return _Consts(w_g[:, : self.z_dim].t(), w_g[:, self.z_dim : zs].t(), w_g[:, zs:], self.s_trans.inp.bias,
                       w, q[:, : self.z_dim], q[:, self.z_dim :])

    def action_term(self, u_prev: Tensor, c: "_Consts") -> Tensor:
        """The action's share of the first layer of g(z_{t-1}, s_{t-1}, u_{t-1}), for a whole
        sequence at once. (Hoisting B_i u_{t-1} as well measured slower: its (B, T, M z_dim)
        gradient is large.)"""
        return nn.functional.linear(u_prev, c.wg_u, c.bg)

    def transition(self, z: Tensor, u: Tensor, alpha: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """Eq. 2.4: mean A(s) z + B(s) u (all M systems in one matmul, then mixed), and the
        generative and inference variances Q_gen(s), Q_inf(s)."""
        w, q = self.system_weights()
        each = (torch.cat([z, u], -1) @ w).view(-1, self.m, self.z_dim)
        mean = torch.bmm(alpha.unsqueeze(1), each).squeeze(1)
        var = alpha @ q
        return mean, var[:, : self.z_dim], var[:, self.z_dim :]

    def s_prior(self, z: Tensor, s: Tensor, u: Tensor) -> Tensor:
        """Raw prior parameters of s_t from (z_{t-1}, s_{t-1}, u_{t-1}); rows with s == 0 (no
        switching variable yet) use the first-step network."""
        trans = self.s_trans(torch.cat([z, s, u], -1))
        is_first = (s == 0).all(-1, keepdim=True)
        if bool(is_first.any()):
            trans = torch.where(is_first, self.s_first(torch.cat([z, u], -1)), trans)
        return trans

    def s_posterior(self, prior_raw: Tensor, meas: tuple[Tensor, Tensor], noise: Tensor | None):
        """Switching posterior s_t: eq. 2.5 (Concrete; ``meas`` = (alpha_meas, gamma)) or
        Gaussian fusion (``meas`` in precision form). ``noise`` (Gumbel or standard normal,
        shaped like s) draws a reparameterised sample; None gives the noise-free value.
        Returns (s_t, the posterior and prior parameters for the KL)."""
        if self.concrete:
            _, t_post = self.temperatures()
            a_meas, gamma = meas
            logits = torch.lerp(a_meas, prior_raw, gamma)  # gamma alpha_trans + (1 - gamma) alpha_meas
            s = torch.softmax((logits if noise is None else logits + noise) / t_post, -1)
            return s, (logits,)
        m_p, v_p = prior_raw[..., : self.s_dim], self._var(prior_raw[..., self.s_dim :])
        m_q, v_q = fusion_precision(meas[0], meas[1], m_p, v_p)
        s = m_q if noise is None else torch.addcmul(m_q, v_q.sqrt(), noise)
        return s, (m_q, v_q, m_p, v_p)

    def concrete_kl(self, q_logits: Tensor, p_logits: Tensor) -> Tensor:
        """KL(Concrete(q, temp_post) || Concrete(p, temp_prior)) by Monte Carlo with
        ``kl_samples`` reparameterised samples, in log space (Maddison et al., 2017)."""
        t_prior, t_post = self.temperatures()
        q = ExpRelaxedCategorical(q_logits.new_tensor(t_post), logits=q_logits)
        p = ExpRelaxedCategorical(q_logits.new_tensor(t_prior), logits=p_logits)
        # q.rsample((kl_samples,)) with the noise of ``noise`` (rows along dim 2: (K, T, B, M))
        eps = torch.finfo(q_logits.dtype).eps
        uniforms = self.noise((self.params.kl_samples, *q.logits.shape), q_logits, 2, uniform=True).clamp(eps, 1 - eps)
        scores = (q.logits - uniforms.log().neg().log()) / q.temperature
        ys = scores - scores.logsumexp(-1, keepdim=True)
        return (q.log_prob(ys) - p.log_prob(ys)).mean(0)

    def _noise(self, shape: tuple[int, ...], like: Tensor, batch_dim: int = 0) -> Tensor:
        """Noise of the switching sample: Gumbel (Concrete) or standard normal."""
        if self.concrete:
            u = self.noise(shape, like, batch_dim, uniform=True).clamp_(1e-10, 1 - 1e-7)
            return -torch.log(-torch.log(u))
        return self.noise(shape, like, batch_dim)

    def initial(self, x: Tensor, u: Tensor, sample: bool) -> tuple[Tensor, Tensor]:
        """z_1 = t(h), h ~ q(h | x_{1:k}, u_{1:k-1}); returns (z_1, KL(q(h) || N(0, I)))."""
        k = self.params.init_steps
        inp = torch.cat([x[:, :k].flatten(1), u[:, : k - 1].flatten(1)], -1)
        raw = self.q_init(inp)
        m, v = raw[:, : self.z_dim], self._var(raw[:, self.z_dim :])
        h = m + v.sqrt() * self.noise(m.shape, m) if sample else m
        return self.t_init(h), kl_normal(m, v, torch.zeros_like(m), torch.ones_like(v))

    def _measure(self, x: Tensor, u_lstm: Tensor, lstm_state=None, reverse: bool = False):
        """Everything the observations give, for a whole sequence at once: q_meas(z_t | x_t)
        in precision form (mean / var, 1 / var), q_meas(s_t) ((alpha_meas, gamma) or
        precision form) and the LSTM state."""
        feats = self.q_meas.features(x)
        raw = self.q_meas.out(feats)
        p_z = self._var(raw[..., self.z_dim :]).reciprocal()
        inp = torch.cat([feats, u_lstm], -1)
        if reverse:
            out, lstm_state = self.s_lstm(inp.flip(1))
            out = out.flip(1)
        else:
            out, lstm_state = self.s_lstm(inp, lstm_state)
        s_raw = self.s_meas_head(out)
        if self.concrete:
            a_meas, gate = s_raw.chunk(2, -1)
            s_meas = (a_meas, torch.sigmoid(gate))
        else:
            p_s = self._var(s_raw[..., self.s_dim :]).reciprocal()
            s_meas = (s_raw[..., : self.s_dim] * p_s, p_s)
        return (raw[..., : self.z_dim] * p_z, p_z), s_meas, lstm_state

    def fuse_step(self, z, s, u, z_meas, s_meas, g_u, c: "_Consts", first: bool, s_noise=None, z_noise=None):
        """One inference step t >= 2 from (z_{t-1}, s_{t-1}): s_t from eq. 2.5 / fusion, then
        z_t by fusion of q_meas(z_t) and q_trans(z_t | z_{t-1}, s_t, u_{t-1}). ``g_u`` is the
        ``action_term`` of u_{t-1} and ``c`` the ``window_constants``. Returns
        (z_t, s_t, (m_q, v_q, transition mean, alpha, prior parameters of s, s posterior stats))."""
        if first:
            prior_raw = self.s_first(torch.cat([z, u], -1))
        else:
            prior_raw = self.s_trans.head(torch.addmm(torch.addmm(g_u, z, c.wg_z), s, c.wg_s))
        s_t, s_stats = self.s_posterior(prior_raw, s_meas, s_noise)
        alpha = self.alpha(s_t)
        mean = torch.bmm(alpha.unsqueeze(1), (torch.cat([z, u], -1) @ c.w_sys).view(-1, self.m, self.z_dim)).squeeze(1)
        m_q, v_q = fusion_precision(z_meas[0], z_meas[1], mean, alpha @ c.q_inf)
        z_t = m_q if z_noise is None else torch.addcmul(m_q, v_q.sqrt(), z_noise)
        return z_t, s_t, (m_q, v_q, mean, alpha, prior_raw, s_stats)

    def _window_start(self, x: Tensor, u: Tensor, sample: bool):
        """What a pass over a window computes before the recursion: u_{t-1}, the
        measurements (``_measure``), the window constants and action terms, the initial state
        (z_1, KL of h) and the empty first switching variable."""
        u_prev = torch.cat([torch.zeros_like(u[:, :1]), u[:, :-1]], 1)
        reverse = self.params.s_meas == "backward"
        z_meas, s_meas, lstm_state = self._measure(x, u if reverse else u_prev, reverse=reverse)
        c = self.window_constants()
        return (u_prev, z_meas, s_meas, lstm_state, c, self.action_term(u_prev, c), self.initial(x, u, sample),
                x.new_zeros(x.shape[0], self.s_dim))

    def _run(self, x: Tensor, u: Tensor, sample: bool, kl: bool):
        """Batched inference over a window: states (B, T, state_dim), the summed KLs of z and
        s per sequence (when ``kl``), the KL of the initial state and the LSTM state. The
        per-step inputs are split along time once (``unbind``: one autograd node each, not
        one per step) and everything that does not depend on the recursion is hoisted. With
        ``fused`` steps t >= 3 run as one ``FusedRecursion`` node (``fused_filter`` without
        gradients)."""
        b, t_len, _ = x.shape
        if t_len < self.params.init_steps:
            raise UsageError(f"windows need at least init_steps={self.params.init_steps} steps, got {t_len}")
        u_prev, z_meas, s_meas, lstm_state, c, g_u, (z, kl_h), s = self._window_start(x, u, sample)
        zs, ss, stats = [z.unsqueeze(0)], [s.unsqueeze(0)], []
        if t_len > 1:
            steps = [t.transpose(0, 1).contiguous() for t in (*z_meas, *s_meas, g_u, u_prev)]  # (T, B, .)
            if sample:
                noise = (self._noise((t_len, b, self.s_dim), x, 1), self.noise((t_len, b, self.z_dim), x, 1))
            else:
                noise = (x.new_zeros(t_len, b, self.s_dim), x.new_zeros(t_len, b, self.z_dim))
            fused = self.params.fused and t_len > 2
            per_step = [seq.unbind(0) for seq in (*steps, *noise)] if not fused else None
            for t in range(1, 2 if fused else t_len):
                zm, zp, sm, sp, gu, up, ns, nz = (seq[t] for seq in (per_step or (*steps, *noise)))
                z, s, st = self.fuse_step(z, s, up, (zm, zp), (sm, sp), gu, c, first=t == 1,
                                          s_noise=ns if sample else None, z_noise=nz if sample else None)
                zs.append(z.unsqueeze(0))
                ss.append(s.unsqueeze(0))
                stats.append([v.unsqueeze(0) for v in (*st[:5], *st[5][:2])])  # s stats: posterior only
            if fused:
                out = self._fused_steps(z, s, [seq[2:] for seq in steps], [n[2:] for n in noise], c)
                zs.append(out[0])
                ss.append(out[1])
                stats.append(out[2:])
        kl_z = kl_s = x.new_zeros(b)
        if kl and stats:
            m_q, v_q, mean, alpha, prior_raw, *s_stats = (torch.cat(parts) for parts in zip(*stats))
            kl_z = kl_normal(m_q, v_q, mean, alpha @ c.q_gen).sum(0)
            if self.concrete:
                kl_s = self.concrete_kl(s_stats[0], prior_raw).sum(0)
            else:
                kl_s = kl_normal(*s_stats, prior_raw[..., : self.s_dim], self._var(prior_raw[..., self.s_dim :])).sum(0)
        states = torch.cat([torch.cat(zs).transpose(0, 1), torch.cat(ss).transpose(0, 1)], -1)
        return states, kl_z, kl_s, kl_h, lstm_state

    def _fused_steps(self, z, s, steps, noise, c: "_Consts") -> list[Tensor]:
        """Steps t >= 3 of the recursion as one ``FusedRecursion`` node, or ``fused_filter``
        when gradients are off (same values and gradients as ``fuse_step`` in a loop, faster):
        stacks (T-2, B, .) of z, s and the statistics ``fuse_step`` returns (the Concrete ones
        without the empty second)."""
        zm, zp, sm, sp, gu, up = steps
        net = self.s_trans
        cfg = FusedConfig(self.concrete, self.params.mixing == "sigmoid", self.temperatures()[1], self.z_dim,
                          self.s_dim, self.m, len(net.blocks), MIN_VAR)
        mix = (None, None) if self.concrete else (self.mix.weight, self.mix.bias)
        blocks = [w for blk in net.blocks for w in (blk.fc1.weight, blk.fc1.bias, blk.fc2.weight, blk.fc2.bias)]
        run = FusedRecursion.apply if torch.is_grad_enabled() else fused_filter
        out = run(cfg, z, s, gu, up, zm, zp, sm, sp, *noise, c.wg_z, c.wg_s, net.out.weight, net.out.bias, *mix,
                  c.w_sys, c.q_inf, *blocks)
        return list(out[:8]) if self.concrete else list(out)

    @torch.no_grad()
    def diagnostics(self, x: Tensor, u: Tensor) -> dict[str, float | list[float]]:
        """Where the filter's information flows, on windows x (B, T, obs), u (B, T, act),
        noise-free, over steps t >= 3 (the README's chapter-2 ablations):

        - ``measurement_weight``: the weight of mu_meas in the fused mean (section 2.3.2,
          sigma_trans^2 / (sigma_meas^2 + sigma_trans^2)), mean over steps and dimensions;
        - ``kl_z``, ``kl_s``: the two KL terms of eq. 2.7 per step (nats, s unscaled by beta);
        - ``s_channel``: E||mu_trans(prior s_t) - mu_q||^2 / E||mu_trans(s_t) - mu_q||^2, the
          transition under the prior's switching variables against under the posterior's:
          about 1 where s_t follows its prior, far above 1 where s_t carries what the
          observation says into z (which open-loop prediction, s from the prior, lacks);
        - ``alpha_entropy``: entropy of the mixing weights over log M (1: uniform mix);
          ``alpha_usage``: their mean per base system."""
        t_len = x.shape[1]
        if t_len < max(3, self.params.init_steps):
            raise UsageError(f"diagnostics need windows of at least {max(3, self.params.init_steps)} steps, got {t_len}")
        u_prev, z_meas, s_meas, _, c, g_u, (z, _), s = self._window_start(x, u, False)
        rows: dict[str, list[Tensor]] = {k: [] for k in ("weight", "kl_z", "kl_s", "d_prior", "d_post", "alpha")}
        for t in range(1, t_len):
            z_prev, up = z, u_prev[:, t]
            z, s, (m_q, v_q, mean, alpha, prior_raw, s_stats) = self.fuse_step(
                z, s, up, (z_meas[0][:, t], z_meas[1][:, t]), (s_meas[0][:, t], s_meas[1][:, t]), g_u[:, t], c,
                first=t == 1)
            if t < 2:
                continue
            v_trans = alpha @ c.q_inf
            rows["weight"].append(v_trans / (v_trans + z_meas[1][:, t].reciprocal()))
            rows["kl_z"].append(kl_normal(m_q, v_q, mean, alpha @ c.q_gen))
            if self.concrete:
                t_prior, _ = self.temperatures()
                rows["kl_s"].append(self.concrete_kl(s_stats[0].unsqueeze(0), prior_raw.unsqueeze(0))[0])
                a_prior = torch.softmax(prior_raw / t_prior, -1)
            else:
                m_p, v_p = prior_raw[..., : self.s_dim], self._var(prior_raw[..., self.s_dim :])
                rows["kl_s"].append(kl_normal(s_stats[0], s_stats[1], m_p, v_p))
                a_prior = self.alpha(m_p)
            mean_prior, _, _ = self.transition(z_prev, up, a_prior)
            rows["d_prior"].append(((mean_prior - m_q) ** 2).sum(-1))
            rows["d_post"].append(((mean - m_q) ** 2).sum(-1))
            rows["alpha"].append(alpha)
        if not rows["alpha"]:
            raise UsageError(f"diagnostics need windows of at least 3 steps, got {t_len}")
        r = {k: torch.stack(v) for k, v in rows.items()}
        a = r["alpha"]
        entropy = -(a * a.clamp_min(1e-12).log()).sum(-1).mean() / math.log(self.m) if self.m > 1 else a.new_zeros(())
        return {"measurement_weight": float(r["weight"].mean()), "kl_z": float(r["kl_z"].mean()),
                "kl_s": float(r["kl_s"].mean()), "s_channel": float(r["d_prior"].mean() / r["d_post"].mean().clamp_min(1e-12)),
                "alpha_entropy": float(entropy), "alpha_usage": a.mean((0, 1)).tolist()}

    # -- the LatentModel interface -------------------------------------------------------
    def loss(self, batch: Batch, step: int = 0) -> tuple[Tensor, dict[str, float]]:
        """Negative ELBO (eq. 2.7) plus reward NLL (eq. 3.6), per time step."""
        self.train_step.fill_(step)
        states, kz, ks, kh, _ = self._run(batch.x, batch.u, sample=True, kl=True)
        b, t_len, _ = batch.x.shape
        mean, std = self.decode(states)
        recon = gaussian_nll(batch.x, mean, std).sum(1)
        elbo = -(recon + kz + kh) - self.params.beta * ks
        r_mean = self.reward(states.detach(), batch.u, batch.g, batch.u_prev)
        r_nll = gaussian_nll(batch.r.unsqueeze(-1), r_mean.unsqueeze(-1), self.log_std_r.exp().expand(1)).sum(1)
        n = b * t_len
        loss = (r_nll.sum() - elbo.sum()) / n
        parts = {"elbo": elbo, "recon": recon, "kl_z": kz + kh, "kl_s": ks, "reward_nll": r_nll}
        return loss, {k: float(v.detach().sum()) / n for k, v in parts.items()}

    def filter(self, x: Tensor, u: Tensor, sample: bool = False) -> Tensor:
        return self._run(x, u, sample=sample, kl=False)[0]

    def initial_belief(self, batch_size: int) -> Belief:
        return Belief(state=self.log_std_r.new_zeros(batch_size, self.state_dim), memory=(), t=0)

    def filter_step(self, belief: Belief, u_prev: Tensor, x: Tensor, sample: bool = False) -> Belief:
        """Online filter (forward q_meas(s) only). For t < init_steps the observations are
        buffered and the state is provisional; from then on it equals ``filter``."""
        if self.params.s_meas != "forward":
            raise UsageError("online filtering needs s_meas='forward' (a backward LSTM sees the future)")
        k, t = self.params.init_steps, belief.t
        x = x.unsqueeze(1)
        if t < k:
            xs = x if t == 0 else torch.cat([belief.memory[0], x], 1)
            us = u_prev.new_zeros(x.shape[0], 0, self.act_dim) if t == 0 else torch.cat([belief.memory[1], u_prev.unsqueeze(1)], 1)
            if t + 1 < k:  # provisional: pad with the last observation and zero actions
                pad = k - t - 1
                xp = torch.cat([xs, xs[:, -1:].expand(-1, pad, -1)], 1)
                up = torch.cat([us, us.new_zeros(us.shape[0], pad + 1, self.act_dim)], 1)
                state = self._run(xp, up, sample=sample, kl=False)[0][:, t]
                return Belief(state=state, memory=(xs, us), t=t + 1)
            u_full = torch.cat([us, us.new_zeros(us.shape[0], 1, self.act_dim)], 1)
            states, _, _, _, (h, c) = self._run(xs, u_full, sample=sample, kl=False)
            return Belief(state=states[:, -1], memory=(h, c), t=t + 1)
        z, s = self.split(belief.state)
        z_meas, s_meas, (h, c) = self._measure(x, u_prev.unsqueeze(1), lstm_state=belief.memory)
        consts = self.window_constants()
        g_u = self.action_term(u_prev, consts)
        noise = (self._noise(s.shape, s), torch.randn_like(z)) if sample else (None, None)
        z, s, stats = self.fuse_step(
            z, s, u_prev, (z_meas[0][:, 0], z_meas[1][:, 0]), (s_meas[0][:, 0], s_meas[1][:, 0]), g_u, consts,
            first=t == 1, s_noise=noise[0], z_noise=noise[1],
        )
        s_std = torch.full_like(s, math.nan) if self.concrete else stats[5][1].sqrt()
        return Belief(state=torch.cat([z, s], -1), memory=(h, c), t=t + 1, std=torch.cat([stats[1].sqrt(), s_std], -1))

    def imagine(self, state: Tensor, u: Tensor, sample: bool = True) -> Tensor:
        """Prior step: s_{t+1} ~ p(s | s_t, z_t, u_t), z_{t+1} ~ N(A(s) z + B(s) u, Q_gen(s))."""
        z, s = self.split(state)
        raw = self.s_prior(z, s, u)
        if self.concrete:
            t_prior, _ = self.temperatures()
            s_next = torch.softmax((raw + self._noise(raw.shape, raw) if sample else raw) / t_prior, -1)
        else:
            m, v = raw[..., : self.s_dim], self._var(raw[..., self.s_dim :])
            s_next = m + v.sqrt() * torch.randn_like(m) if sample else m
        mean, v_gen, _ = self.transition(z, u, self.alpha(s_next))
        z_next = mean + v_gen.sqrt() * torch.randn_like(mean) if sample else mean
        return torch.cat([z_next, s_next], -1)

    def decode(self, state: Tensor) -> tuple[Tensor, Tensor]:
        mean = self.decoder(state[..., : self.z_dim])
        std = self.log_std_x.clamp(math.log(1e-3), math.log(10.0)).exp().expand_as(mean)
        return mean, std

    def reward(self, state: Tensor, u: Tensor, g: Tensor, u_prev: Tensor) -> Tensor:
        u, u_prev = self.reward_action_inputs(u, u_prev)
        return self.reward_head(torch.cat([state[..., : self.z_dim], u, u_prev, g], -1)).squeeze(-1)


class FusionParams(SLDSParams):
    """Hyperparameters of DVBF-Fusion: the SLDS-DVBF with one base system."""

    num_systems: Literal[1] = Field(1, description="One linear system (A, B, Q): DVBF-Fusion does not switch.")
    mixing: Literal["softmax"] = Field("softmax", description="softmax over one system is 1, so s never enters the transition (sigmoid would scale it).")
    beta: float = Field(0.0, ge=0, description="Scale of the switching KL: 0, so the unused switching networks do not shape q_meas(z) through the features they share.")


class DVBFFusion(SLDSDVBF):
    """DVBF-Fusion (Karl et al., 2019), the thesis's closest baseline (Table 2.2): the same
    filter, fusion of q_meas(z_t) and q_trans(z_t), with a single linear system, z_t =
    A z_{t-1} + B u_{t-1} + noise. It is the SLDS-DVBF with ``num_systems=1``: alpha(s) = 1
    whatever s, so the switching variables (kept, tiny, for one code path) affect nothing but
    their own KL, which ``beta=0`` leaves out."""

    name = "dvbf-fusion"
    Params = FusionParams
    presets = MODEL_PRESETS["dvbf-fusion"]
