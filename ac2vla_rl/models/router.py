"""The action-prior router: action context -> cache, token and layer gates (paper Sec. 3.2).

One function per equation:

- :func:`pool_vision` (eq. cond_vis): ``s^v = (MeanPool(V) + MaxPool(V)) / 2``;
- :func:`pool_text` (eq. cond_txt): ``s^u = (E[l] + MeanPool(E)) / 2`` with ``l`` the last valid
  token under the mask (mean pooling over valid tokens);
- :func:`step_embedding`: the sinusoidal ``e(tau_t)`` of the step index;
- :func:`cache_cue`: ``s^c``, the quantised action-delta norm (one-hot), compact cache statistics
  (fraction of slots filled, the episode's hit rate so far, mean slot age) and the availability
  probe (whether the current key is in the cache);
- :class:`ActionPriorRouter` (eq. cond_fuse): ``c_t = f_fuse(psi_a(a_{t-1}), psi_v(s^v),
  psi_u(s^u), psi_tau(e(tau)), psi_c(s^c))``, all inputs detached, and the heads
  :func:`cache_gate` (eq. cache_gate), :func:`token_keep_scores` (eq. tok_score) and
  :func:`layer_gates` (eq. lay_gate).

An addition to the paper, off unless ``RouterConfig(budget_gate=True)``: a fourth head,
:func:`full_budget_probability`, ``p_full = sigmoid(w_f^T c + b_f)``, the probability that this
step needs every vision token (distillation supervises it with the frames whose pruned feature
is far from the teacher's, :func:`~ac2vla_rl.distill.losses.budget_labels`), and
:func:`token_budget_gate`, the step's choice: a missed step keeps every token when
``p_full >= tau_full`` (``RoutingConfig.tau_full``), else the ``keep_ratio`` top-k.

Examples:
    >>> import torch
    >>> from ac2vla_rl.models import VLAConfig
    >>> from ac2vla_rl.models.router import ActionPriorRouter, RouterConfig
    >>> cfg = VLAConfig(d_model=32, n_heads=2, n_layers=3)
    >>> router = ActionPriorRouter(cfg, RouterConfig(hidden=16))
    >>> V = torch.randn(2, cfg.n_vision, 32); E = torch.randn(2, 5, 32)
    >>> out = router(V, E, None, prev_action=torch.zeros(2, 7), step=torch.tensor([[0], [4]]),
    ...              cue=torch.zeros(2, router.cue_dim))
    >>> out.p_cache.shape, out.token_scores.shape, out.layer_probs.shape
    (torch.Size([2, 1]), torch.Size([2, 100]), torch.Size([2, 3]))
    >>> bool((out.layer_probs > 0.9).all())  # the layer bias makes every layer run at first
    True
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Any, NamedTuple

import torch
import torch.nn.functional as F
from torch import nn

from ac2vla_rl.models.config import VLAConfig, dataclass_from_dict

__all__ = [
    "ActionPriorRouter",
    "RouterConfig",
    "RouterOutput",
    "cache_cue",
    "cache_gate",
    "full_budget_probability",
    "geometric_prior",
    "layer_gates",
    "no_plan_cue",
    "plan_cue",
    "plan_cue_dim",
    "pool_text",
    "pool_vision",
    "spread_order",
    "step_embedding",
    "token_budget_gate",
    "token_keep_scores",
]


@dataclass
class RouterConfig:
    """Configuration of :class:`ActionPriorRouter` (and of the cache key it routes with).

    Examples:
        >>> from ac2vla_rl.models.router import RouterConfig
        >>> RouterConfig.from_dict(RouterConfig().to_dict()) == RouterConfig()
        True
    """

    #: shared hidden width of the projections and the fusion MLP (docs/design.md: 128)
    hidden: int = 128
    #: cache-gate temperature T_cache
    t_cache: float = 1.0
    #: initial cache-gate bias (sigmoid(0) = 0.5: an untrained router requests at tau_cache 0.2)
    cache_bias_init: float = 0.0
    #: initial layer-gate bias: sigmoid(4) = 0.98, every layer runs at the start
    layer_bias_init: float = 4.0
    #: size of the sinusoidal step embedding
    step_dim: int = 32
    #: period scale of the step embedding (steps beyond it wrap smoothly)
    max_steps: int = 1000
    #: bins of Quant(||Delta a||) (cache key and cue)
    delta_bins: int = 8
    #: upper edge of the last regular bin of ||Delta a|| (the demos' 99th percentile is ~2,
    #: their median ~0.1)
    delta_max_norm: float = 1.0
    #: sign bits of the vision hash (16: on demo frames, 39% of consecutive frames and 10% of
    #: frames 20 steps apart share a hash; 96% survive 1e-3 feature noise)
    hash_bits: int = 16
    #: seed of the hash's fixed random projection
    hash_seed: int = 0
    #: use the action-context inputs (a(t-1), step, cache cue); False is the visual-only router
    action_context: bool = True
    #: learnable weight gamma of the geometric prior g (initial value)
    prior_weight_init: float = 0.0
    #: learned per-position token logits b_i added to the keep scores, initialised from a
    #: farthest-point spread order (:func:`spread_order`), so that the first top-k keeps tokens
    #: spread over the image (on Lift frames 40 spread tokens move z by half as much as the
    #: top-40 of the cognition token's attention). On by default, as distillation starts from
    #: it: without b_i an untrained router's scores project every token on one random
    #: direction, which keeps the plain table and drops the robot and the objects (the routers
    #: before 2026-12-20 store ``False``)
    position_bias: bool = True
    #: the initial b_i run linearly from +scale (first in the spread order) to -scale (last)
    position_bias_scale: float = 2.0
    #: a fourth head, the token budget gate's ``p_full`` (an addition to the paper; used when
    #: ``RoutingConfig.tau_full < 1``); False for the routers before it
    budget_gate: bool = False
    #: initial bias of the budget head: sigmoid(-4) = 0.02, no step asks for every token at first
    budget_bias_init: float = -4.0
    #: the plan cue (:func:`plan_cue`) after the cache cue: the age of the plan a reuse would
    #: execute (one-hot over 0 .. chunk length) and how far the scene moved since it was made
    #: (:func:`~ac2vla_rl.models.cache.scene_change`), for ``RoutingConfig.reuse="latest"``;
    #: False for the routers before it
    plan_cue: bool = False

    def to_dict(self) -> dict[str, Any]:
        """Plain dict (stored in checkpoints)."""
        return asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> RouterConfig:
        """From :meth:`to_dict`; unknown keys raise ``ValueError``. A dict written before
        ``position_bias`` existed (no such key) is a router without per-position logits.

        Examples:
            >>> from ac2vla_rl.models.router import RouterConfig
            >>> RouterConfig.from_dict({"hidden": 32}).position_bias
            False
        """
        return dataclass_from_dict(cls, {"position_bias": False, **data})


class RouterOutput(NamedTuple):
    """The router's gates: ``p_cache`` ``[B, 1]``, ``token_scores`` ``[B, N_v]`` (None when not
    asked for), ``layer_probs`` ``[B, L]`` (None when not asked for), ``c`` ``[B, hidden]``, and
    ``p_full`` ``[B, 1]`` (the token budget gate's probability; None without that head or when
    the token head is not asked for)."""

    p_cache: torch.Tensor | None
    token_scores: torch.Tensor | None
    layer_probs: torch.Tensor | None
    c: torch.Tensor
    p_full: torch.Tensor | None = None


def pool_vision(tokens: torch.Tensor) -> torch.Tensor:
    """Eq. cond_vis: ``(MeanPool(V) + MaxPool(V)) / 2``, ``[B, N, d] -> [B, d]``."""
    return 0.5 * (tokens.mean(-2) + tokens.amax(-2))


def pool_text(tokens: torch.Tensor, mask: torch.Tensor | None) -> torch.Tensor:
    """Eq. cond_txt: ``(E[l] + MeanPool(E)) / 2``, ``l`` the last valid token (mean over valid).

    ``tokens`` ``[B, T, d]``; ``mask`` bool ``[B, T]`` (None: all valid).
    """
    if mask is None:
        return 0.5 * (tokens[:, -1] + tokens.mean(-2))
    m = mask.to(tokens.dtype)[..., None]
    mean = (tokens * m).sum(-2) / m.sum(-2).clamp_min(1.0)
    pos = torch.arange(mask.shape[-1], device=mask.device)
    last = torch.where(mask, pos, torch.zeros_like(pos)).amax(-1)
    last_tok = tokens.gather(1, last[:, None, None].expand(-1, 1, tokens.shape[-1]))[:, 0]
    return 0.5 * (last_tok + mean)


def step_embedding(step: torch.Tensor, dim: int, max_steps: int = 1000) -> torch.Tensor:
    """Sinusoidal ``e(tau)`` ``[B, dim]`` of integer steps ``[B]`` / ``[B, 1]`` (Transformer style)."""
    if dim % 2:
        raise ValueError(f"step embedding size must be even, got {dim}")
    t = step.reshape(-1).float()
    freqs = torch.exp(
        -math.log(max_steps)
        * torch.arange(dim // 2, device=t.device, dtype=torch.float32)
        / (dim // 2)
    )
    ang = t[:, None] * freqs[None]
    return torch.cat((ang.sin(), ang.cos()), dim=-1)


def cache_cue(
    delta_bin: torch.Tensor,
    num_bins: int,
    valid: torch.Tensor | None,
    age: torch.Tensor | None,
    hits: torch.Tensor | None,
    requests: torch.Tensor | None,
    available: torch.Tensor | None,
) -> torch.Tensor:
    """``s^c`` ``[B, num_bins + 4]``: one-hot Quant(||Delta a||), fraction of slots filled, the
    episode's hit rate so far, mean age of filled slots / 100, and the availability probe (1 when
    the current key is in the cache). Cache entries that are None (no cache) count as empty."""
    b = delta_bin.shape[0]
    dev = delta_bin.device
    onehot = F.one_hot(delta_bin.reshape(-1).clamp(0, num_bins - 1), num_bins).float()
    zeros = torch.zeros(b, device=dev)
    if valid is None:
        filled, rate, mean_age = zeros, zeros, zeros
    else:
        vf = valid.float()
        filled = vf.mean(-1)
        mean_age = (age.float() * vf).sum(-1) / vf.sum(-1).clamp_min(1.0) / 100.0
        req = requests.reshape(-1).float()
        rate = torch.where(req > 0, hits.reshape(-1).float() / req.clamp_min(1.0), zeros)
    probe = zeros if available is None else available.reshape(-1).float()
    return torch.cat((onehot, torch.stack((filled, rate, mean_age, probe), dim=-1)), dim=-1)


def plan_cue_dim(chunk_len: int) -> int:
    """Width of :func:`plan_cue` for chunks of ``chunk_len`` actions."""
    return chunk_len + 2


def plan_cue(
    lag: torch.Tensor, available: torch.Tensor, change: torch.Tensor, chunk_len: int
) -> torch.Tensor:
    """The plan cue ``[B, chunk_len + 2]`` (``RouterConfig.plan_cue``): one-hot of the age of the
    plan a reuse would execute (``lag`` int64 ``[B]``, the steps since it was made, clipped to
    ``chunk_len``; all zeros where no plan is ``available``), and the share of the vision
    code's bits that changed since that plan's frame (``change`` ``[B]``, 1 where none is
    available).

    Examples:
        >>> import torch
        >>> from ac2vla_rl.models.router import plan_cue
        >>> plan_cue(torch.tensor([2, 0]), torch.tensor([True, False]),
        ...          torch.tensor([0.25, 0.0]), chunk_len=3).tolist()
        [[0.0, 0.0, 1.0, 0.0, 0.25], [0.0, 0.0, 0.0, 0.0, 1.0]]
    """
    onehot = F.one_hot(lag.reshape(-1).clamp(0, chunk_len), chunk_len + 1).float()
    avail = available.reshape(-1, 1)
    onehot = onehot * avail.float()
    change = torch.where(avail[:, 0], change.reshape(-1).float(), torch.ones_like(change.float()))
    return torch.cat((onehot, change[:, None]), dim=-1)


def no_plan_cue(batch: int, chunk_len: int, device: Any = None) -> torch.Tensor:
    """:func:`plan_cue` where no plan is available (no cache, or an empty one)."""
    none = torch.zeros(batch, dtype=torch.bool, device=device)
    zero = torch.zeros(batch, dtype=torch.long, device=device)
    return plan_cue(zero, none, zero.float(), chunk_len)


def geometric_prior(grid: int) -> torch.Tensor:
    """``g`` ``[grid * grid]``: 1 at the image centre falling to 0 at the corners (a centre prior)."""
    c = (grid - 1) / 2
    r, col = torch.meshgrid(torch.arange(grid), torch.arange(grid), indexing="ij")
    d2 = ((r - c) ** 2 + (col - c) ** 2).float().reshape(-1)
    return 1.0 - d2 / max(float(d2.max()), 1.0)


def cache_gate(logit: torch.Tensor, t_cache: float) -> torch.Tensor:
    """Eq. cache_gate: ``p_cache = sigmoid((w^T c + b) / T_cache)`` from the logit ``w^T c + b``."""
    return torch.sigmoid(logit / t_cache)


def token_keep_scores(
    v_proj: torch.Tensor,
    c_proj: torch.Tensor,
    prior: torch.Tensor,
    gamma: torch.Tensor,
    position: torch.Tensor | None = None,
) -> torch.Tensor:
    """Eq. tok_score: ``sigmoid(<W_v v_i, W_c c> + gamma g_i [+ b_i])``, ``[B, N]``.

    ``v_proj`` ``[B, N, r]`` = ``W_v v_i``; ``c_proj`` ``[B, r]`` = ``W_c c`` (already scaled by
    ``1 / sqrt(r)`` in :class:`ActionPriorRouter`, which keeps the initial logits near 0);
    ``position`` ``[N]`` the learned per-position logits ``b_i`` (``RouterConfig.position_bias``).
    """
    logits = (v_proj @ c_proj[..., None])[..., 0] + gamma * prior
    if position is not None:
        logits = logits + position
    return torch.sigmoid(logits)


def spread_order(grid: int) -> torch.Tensor:
    """The ``grid * grid`` patch indices in farthest-point order from the centre: every prefix of
    it is spread evenly over the image.

    Examples:
        >>> from ac2vla_rl.models.router import spread_order
        >>> order = spread_order(4)
        >>> sorted(order.tolist()) == list(range(16)), order[:2].tolist()
        (True, [5, 15])
    """
    rows, cols = torch.meshgrid(torch.arange(grid), torch.arange(grid), indexing="ij")
    pts = torch.stack((rows, cols), -1).reshape(-1, 2).float()
    centre = (grid - 1) / 2
    order = [int(((pts - centre) ** 2).sum(-1).argmin())]
    dist = ((pts - pts[order[0]]) ** 2).sum(-1)
    for _ in range(grid * grid - 1):
        nxt = int(dist.argmax())
        order.append(nxt)
        dist = torch.minimum(dist, ((pts - pts[nxt]) ** 2).sum(-1))
    return torch.tensor(order)


def full_budget_probability(logit: torch.Tensor) -> torch.Tensor:
    """The token budget gate's ``p_full = sigmoid(w_f^T c + b_f)`` ``[B, 1]`` from its logit: the
    probability that this step needs every vision token (an addition to the paper)."""
    return torch.sigmoid(logit)


def token_budget_gate(p_full: torch.Tensor, tau_full: float) -> torch.Tensor:
    """The token budget gate's decision, bool ``[B]``: True where a step keeps every vision
    token (``p_full >= tau_full``; ``tau_full = 1.0`` never), else it keeps the ``keep_ratio``
    top-k of its scores.

    Examples:
        >>> import torch
        >>> from ac2vla_rl.models.router import token_budget_gate
        >>> token_budget_gate(torch.tensor([[0.9], [0.2]]), 0.5).tolist()
        [True, False]
        >>> token_budget_gate(torch.tensor([[1.0]]), 1.0).tolist()
        [False]
    """
    if tau_full >= 1.0:
        return torch.zeros(p_full.shape[0], dtype=torch.bool, device=p_full.device)
    return p_full.reshape(-1) >= tau_full


def layer_gates(logits: torch.Tensor) -> torch.Tensor:
    """Eq. lay_gate: ``p_lay = sigmoid(W_l c + b_l)``, ``[B, L]``."""
    return torch.sigmoid(logits)


class ActionPriorRouter(nn.Module):
    """The AC² router (eq. cond_fuse and the three gate heads).

    Args:
        vla_config: the teacher's :class:`VLAConfig` (width ``d``, ``N_v``, ``L``, action size).
        config: :class:`RouterConfig`.

    ``forward(V, E, text_mask, prev_action, step, cue, *, tokens=True, layers=True)`` takes the
    vision tokens ``V`` ``[B, N_v, d]``, the projected instruction tokens ``E`` ``[B, T, d]`` with
    their mask, ``prev_action`` ``[B, A]`` (a(t-1), zeros at the first step), ``step`` ``[B, 1]``
    (``step_count``) and the cache cue ``[B, cue_dim]`` (:func:`cache_cue`); everything is
    detached. It returns :class:`RouterOutput`; the token and layer heads run only when asked
    (``tokens`` / ``layers``), so an axis that is off costs nothing. With
    ``config.action_context=False`` the action, step and cache inputs are dropped (the
    visual-only router).

    Examples:
        >>> import torch
        >>> from ac2vla_rl.models import VLAConfig
        >>> from ac2vla_rl.models.router import ActionPriorRouter, RouterConfig
        >>> cfg = VLAConfig(d_model=32, n_heads=2, n_layers=2)
        >>> r = ActionPriorRouter(cfg, RouterConfig(hidden=16, action_context=False))
        >>> out = r(torch.randn(1, 100, 32), torch.randn(1, 4, 32), None, torch.zeros(1, 7),
        ...         torch.zeros(1, 1), torch.zeros(1, r.cue_dim), tokens=False)
        >>> out.token_scores is None, out.layer_probs.shape
        (True, torch.Size([1, 2]))
    """

    def __init__(self, vla_config: VLAConfig, config: RouterConfig | None = None):
        super().__init__()
        self.vla_config = vla_config
        self.config = cfg = RouterConfig() if config is None else config
        d, r = vla_config.d_model, cfg.hidden
        self.cue_dim = (
            cfg.delta_bins + 4 + (plan_cue_dim(vla_config.chunk_len) if cfg.plan_cue else 0)
        )
        self.psi_v = nn.Linear(d, r)
        self.psi_u = nn.Linear(d, r)
        n_in = 2
        if cfg.action_context:
            self.psi_a = nn.Linear(vla_config.action_dim, r)
            self.psi_tau = nn.Linear(cfg.step_dim, r)
            self.psi_c = nn.Linear(self.cue_dim, r)
            n_in = 5
        self.fuse = nn.Sequential(nn.Linear(n_in * r, r), nn.GELU(), nn.Linear(r, r))
        self.cache_head = nn.Linear(r, 1)
        self.token_v = nn.Linear(d, r, bias=False)  # W_v
        self.token_c = nn.Linear(r, r, bias=False)  # W_c
        self.prior_weight = nn.Parameter(torch.tensor(float(cfg.prior_weight_init)))
        self.layer_head = nn.Linear(r, vla_config.n_layers)
        self.budget_head = nn.Linear(r, 1) if cfg.budget_gate else None
        self.register_buffer("prior", geometric_prior(vla_config.grid), persistent=False)
        self.position_logits = None
        if cfg.position_bias:
            n = vla_config.n_vision
            init = torch.empty(n)
            init[spread_order(vla_config.grid)] = torch.linspace(
                cfg.position_bias_scale, -cfg.position_bias_scale, n
            )
            self.position_logits = nn.Parameter(init)
        with torch.no_grad():
            self.cache_head.bias.fill_(cfg.cache_bias_init)
            self.layer_head.weight.mul_(0.1)
            self.layer_head.bias.fill_(cfg.layer_bias_init)
            if self.budget_head is not None:
                self.budget_head.weight.mul_(0.1)
                self.budget_head.bias.fill_(cfg.budget_bias_init)

    def add_budget_gate(self) -> None:
        """Give a router built without it the token budget gate's head (``budget_gate``), at
        its initial bias (no step asks for every token), leaving the other weights as they
        are; a no-op when the router has one."""
        if self.budget_head is not None:
            return
        cfg = RouterConfig.from_dict({**self.config.to_dict(), "budget_gate": True})
        p = next(self.parameters())
        head = nn.Linear(cfg.hidden, 1).to(device=p.device, dtype=p.dtype)
        with torch.no_grad():
            head.weight.mul_(0.1)
            head.bias.fill_(cfg.budget_bias_init)
        self.config, self.budget_head = cfg, head

    def condition(
        self,
        V: torch.Tensor,
        E: torch.Tensor,
        text_mask: torch.Tensor | None,
        prev_action: torch.Tensor,
        step: torch.Tensor,
        cue: torch.Tensor,
    ) -> torch.Tensor:
        """Eq. cond_fuse: the condition ``c_t`` ``[B, hidden]`` (inputs detached)."""
        V, E = V.detach(), E.detach()
        parts = [self.psi_v(pool_vision(V)), self.psi_u(pool_text(E, text_mask))]
        if self.config.action_context:
            emb = step_embedding(step.detach(), self.config.step_dim, self.config.max_steps)
            parts += [
                self.psi_a(prev_action.detach().to(V.dtype)),
                self.psi_tau(emb.to(V.dtype)),
                self.psi_c(cue.detach().to(V.dtype)),
            ]
        return self.fuse(torch.cat(parts, dim=-1))

    def forward(
        self,
        V: torch.Tensor,
        E: torch.Tensor,
        text_mask: torch.Tensor | None,
        prev_action: torch.Tensor,
        step: torch.Tensor,
        cue: torch.Tensor,
        *,
        cache: bool = True,
        tokens: bool = True,
        layers: bool = True,
    ) -> RouterOutput:
        c = self.condition(V, E, text_mask, prev_action, step, cue)
        p_cache = cache_gate(self.cache_head(c), self.config.t_cache) if cache else None
        scores = p_full = None
        if tokens:
            c_proj = self.token_c(c) / math.sqrt(self.config.hidden)
            scores = token_keep_scores(
                self.token_v(V.detach()),
                c_proj,
                self.prior,
                self.prior_weight,
                self.position_logits,
            )
            if self.budget_head is not None:
                p_full = full_budget_probability(self.budget_head(c))
        probs = layer_gates(self.layer_head(c)) if layers else None
        return RouterOutput(p_cache, scores, probs, c, p_full)

    def flops(
        self,
        n_vision: int | None = None,
        *,
        cache: bool = True,
        tokens: bool = True,
        layers: bool = True,
    ) -> int:
        """Analytic FLOPs of one forward for one sample (matrix products, 2 per multiply-add),
        with the heads that run (``cache``/``tokens``/``layers``)."""
        cfg, vc = self.config, self.vla_config
        d, r, n = vc.d_model, cfg.hidden, vc.n_vision if n_vision is None else n_vision
        total = 2 * 2 * d * r  # psi_v, psi_u
        n_in = 2
        if cfg.action_context:
            total += 2 * r * (vc.action_dim + cfg.step_dim + self.cue_dim)
            n_in = 5
        total += 2 * (n_in * r * r + r * r)  # fusion MLP
        total += 2 * r if cache else 0  # cache head
        total += 2 * r * vc.n_layers if layers else 0  # layer head
        if tokens:
            total += 2 * n * d * r + 2 * r * r + 2 * n * r  # W_v V, W_c c, the dot products
            total += 2 * r if cfg.budget_gate else 0  # the budget head
        return total
