"""The action head: a small DiT conditioned on ``z_t``, trained as a DDPM, sampled with DDIM.

:class:`DiT` predicts the noise ``eps`` of a noisy action chunk ``[B, H+1, A]`` from the cognition
feature ``z_t`` and the diffusion timestep, with adaLN-Zero conditioning (Peebles & Xie): every
block's shift/scale/gate comes from ``SiLU(z_proj(z) + t_mlp(e(t)))``, zero-initialised so each
block starts as the identity. All blocks' modulations come from one ``Linear``, so sampling
computes them for the 8 DDIM steps at once before the loop; the loop itself runs only the
blocks (the head runs 8 times per control step at batch 1, so its op count is its latency).

:class:`DiffusionActionHead` adds the noise schedule (100 DDPM steps, squared-cosine by
default), the ``eps``-MSE training loss and deterministic DDIM sampling (``eta = 0``: the only
randomness is the initial noise, drawn from an optional ``torch.Generator``).

Examples:
    >>> import torch
    >>> from ac2vla_rl.models import DiffusionActionHead, VLAConfig
    >>> cfg = VLAConfig(d_model=32, n_heads=2, head_width=32, head_heads=2, head_layers=1)
    >>> head = DiffusionActionHead(cfg)
    >>> z = torch.randn(2, 32)
    >>> a1 = head.sample(z, generator=torch.Generator().manual_seed(0))
    >>> a2 = head.sample(z, generator=torch.Generator().manual_seed(0))
    >>> a1.shape, torch.equal(a1, a2)
    (torch.Size([2, 16, 7]), True)
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

from ac2vla_rl.models.backbone import MLP, Attention
from ac2vla_rl.models.config import VLAConfig

__all__ = [
    "DiT",
    "DiTBlock",
    "DiffusionActionHead",
    "alphas_cumprod",
    "ddim_timesteps",
    "shift_chunk",
    "timestep_embedding",
]


def timestep_embedding(
    t: torch.Tensor, dim: int, max_period: float = 10000.0, dtype: torch.dtype = torch.float32
) -> torch.Tensor:
    """Sinusoidal embedding ``[N, dim]`` of timesteps ``t`` ``[N]`` (``cos`` half, ``sin`` half),
    computed in ``dtype`` (a float64 model computes it in float64: a compiled graph may skip
    a float32 round trip that eager code makes, so float64 code must not make one)."""
    half = dim // 2
    freqs = torch.exp(
        -math.log(max_period) * torch.arange(half, dtype=dtype, device=t.device) / half
    )
    args = t.to(dtype)[:, None] * freqs[None]
    return torch.cat((torch.cos(args), torch.sin(args)), dim=-1)


def alphas_cumprod(steps: int, schedule: str = "squaredcos") -> torch.Tensor:
    """``alpha_bar_t`` for ``t = 0 .. steps - 1`` (float64).

    ``"squaredcos"``: Nichol & Dhariwal's cosine schedule, betas clipped at 0.999;
    ``"linear"``: betas linear from 1e-4 to 0.02 (DDPM).
    """
    if schedule == "squaredcos":

        def f(t: float) -> float:
            return math.cos((t / steps + 0.008) / 1.008 * math.pi / 2) ** 2

        betas = torch.tensor(
            [min(1 - f(i + 1) / f(i), 0.999) for i in range(steps)], dtype=torch.float64
        )
    elif schedule == "linear":
        betas = torch.linspace(1e-4, 0.02, steps, dtype=torch.float64)
    else:
        raise ValueError(f"unknown noise schedule {schedule!r}")
    return torch.cumprod(1.0 - betas, dim=0)


def ddim_timesteps(train_steps: int, steps: int) -> list[int]:
    """``steps`` DDPM timesteps, descending from ``train_steps - 1`` to 0 (evenly spaced)."""
    if not 1 <= steps <= train_steps:
        raise ValueError(f"DDIM steps must be in [1, {train_steps}], got {steps}")
    if steps == 1:
        return [train_steps - 1]
    return [round((train_steps - 1) * (1 - i / (steps - 1))) for i in range(steps)]


def shift_chunk(chunk: torch.Tensor, lag: torch.Tensor) -> torch.Tensor:
    """Each chunk ``[B, H+1, A]`` advanced by its ``lag`` ``[B]`` steps: row ``b`` becomes
    ``chunk[b, lag_b:]`` followed by its last action repeated ``lag_b`` times (lag 0: unchanged).

    A chunk decoded from a feature computed ``lag`` steps ago starts at that older step; the
    shifted chunk starts now, as when a chunk is executed open loop.

    Examples:
        >>> import torch
        >>> from ac2vla_rl.models.action_head import shift_chunk
        >>> c = torch.arange(4.0).reshape(1, 4, 1).repeat(2, 1, 1)
        >>> shift_chunk(c, torch.tensor([0, 2]))[..., 0].tolist()
        [[0.0, 1.0, 2.0, 3.0], [2.0, 3.0, 3.0, 3.0]]
    """
    k = chunk.shape[1]
    idx = (torch.arange(k, device=chunk.device)[None] + lag.reshape(-1, 1)).clamp(max=k - 1)
    return chunk.gather(1, idx[..., None].expand(-1, -1, chunk.shape[-1]))


def _modulate(x: torch.Tensor, shift: torch.Tensor, scale: torch.Tensor) -> torch.Tensor:
    return torch.addcmul(shift, x, 1 + scale)


class DiTBlock(nn.Module):
    """DiT block with adaLN-Zero: ``x + g1 * Attn(mod(LN x))``, ``x + g2 * MLP(mod(LN x))``.

    ``forward(x, mod)`` takes this block's precomputed modulation ``[B, 6 w]``.
    """

    def __init__(self, width: int, n_heads: int, mlp_ratio: int = 4):
        super().__init__()
        self.norm1 = nn.LayerNorm(width, elementwise_affine=False, eps=1e-6)
        self.attn = Attention(width, n_heads)
        self.norm2 = nn.LayerNorm(width, elementwise_affine=False, eps=1e-6)
        self.mlp = MLP(width, mlp_ratio * width)

    def forward(self, x: torch.Tensor, mod: torch.Tensor) -> torch.Tensor:
        s1, c1, g1, s2, c2, g2 = mod[:, None, :].chunk(6, dim=-1)
        x = torch.addcmul(x, g1, self.attn(_modulate(self.norm1(x), s1, c1), None))
        return torch.addcmul(x, g2, self.mlp(_modulate(self.norm2(x), s2, c2)))


class DiT(nn.Module):
    """Noise predictor ``eps(x_t, t, z)`` for action chunks ``[B, H+1, A]``.

    Examples:
        >>> import torch
        >>> from ac2vla_rl.models import VLAConfig
        >>> from ac2vla_rl.models.action_head import DiT
        >>> net = DiT(VLAConfig(d_model=32, n_heads=2, head_width=32, head_heads=2))
        >>> eps = net(torch.randn(3, 16, 7), torch.tensor([0, 5, 99]), torch.randn(3, 32))
        >>> eps.shape, bool(eps.abs().max() == 0)  # adaLN-Zero: zero at initialisation
        (torch.Size([3, 16, 7]), True)
    """

    def __init__(self, config: VLAConfig):
        super().__init__()
        w, a = config.head_width, config.action_dim
        self.width = w
        self.in_proj = nn.Linear(a, w)
        self.pos = nn.Parameter(torch.randn(config.chunk_len, w) * 0.02)
        self.z_proj = nn.Linear(config.d_model, w)
        self.t_mlp = nn.Sequential(nn.Linear(w, w), nn.SiLU(), nn.Linear(w, w))
        self.blocks = nn.ModuleList(
            DiTBlock(w, config.head_heads) for _ in range(config.head_layers)
        )
        self.norm_out = nn.LayerNorm(w, elementwise_affine=False, eps=1e-6)
        # all blocks' adaLN modulations (6 w each) and the final layer's (2 w) in one Linear
        self.ada = nn.Linear(w, (6 * config.head_layers + 2) * w)
        self.out = nn.Linear(w, a)
        for layer in (self.ada, self.out):
            nn.init.zeros_(layer.weight)
            nn.init.zeros_(layer.bias)

    def condition(self, z: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        """``z_proj(z) + t_mlp(e(t))`` ``[B, w]``."""
        return self.z_proj(z) + self.t_mlp(timestep_embedding(t, self.width))

    def modulations(self, cond: torch.Tensor) -> torch.Tensor:
        """All modulations ``[..., (6 L + 2) w]`` from conditions ``[..., w]``."""
        return self.ada(F.silu(cond))

    def denoise(self, x: torch.Tensor, mods: torch.Tensor) -> torch.Tensor:
        """``eps`` for noisy chunks ``x`` ``[B, H+1, A]`` given precomputed ``mods`` ``[B, M]``."""
        w = self.width
        h = self.in_proj(x) + self.pos
        for i, block in enumerate(self.blocks):
            h = block(h, mods[:, 6 * w * i : 6 * w * (i + 1)])
        shift, scale = mods[:, None, -2 * w :].chunk(2, dim=-1)
        return self.out(_modulate(self.norm_out(h), shift, scale))

    def forward(self, x: torch.Tensor, t: torch.Tensor, z: torch.Tensor) -> torch.Tensor:
        return self.denoise(x, self.modulations(self.condition(z, t)))


class DiffusionActionHead(nn.Module):
    """:class:`DiT` plus the DDPM noise schedule, the training loss and DDIM sampling.

    Examples:
        >>> import torch
        >>> from ac2vla_rl.models import DiffusionActionHead, VLAConfig
        >>> cfg = VLAConfig(d_model=32, n_heads=2, head_width=32, head_heads=2)
        >>> head = DiffusionActionHead(cfg)
        >>> loss = head.loss(torch.randn(4, 32), torch.rand(4, 16, 7) * 2 - 1)
        >>> loss.shape
        torch.Size([])
    """

    def __init__(self, config: VLAConfig):
        super().__init__()
        self.config = config
        self.net = DiT(config)
        acp = alphas_cumprod(config.diffusion_steps, config.noise_schedule)
        self.register_buffer("alphas_cumprod", acp.float(), persistent=False)
        self._acp = acp.tolist()  # python floats for the sampling loop

    def loss(
        self,
        z: torch.Tensor,
        actions: torch.Tensor,
        generator: torch.Generator | None = None,
        repeats: int = 1,
    ) -> torch.Tensor:
        """``eps``-MSE on ``actions`` ``[B, H+1, A]`` with ``repeats`` noise draws per sample."""
        if repeats > 1:
            z = z.repeat_interleave(repeats, dim=0)
            actions = actions.repeat_interleave(repeats, dim=0)
        n = actions.shape[0]
        gen_device = generator.device if generator is not None else actions.device
        t = torch.randint(
            0, self.config.diffusion_steps, (n,), generator=generator, device=gen_device
        ).to(actions.device)
        noise = torch.randn(actions.shape, generator=generator, device=gen_device).to(actions)
        ab = self.alphas_cumprod[t].to(actions.dtype)[:, None, None]
        x_t = ab.sqrt() * actions + (1 - ab).sqrt() * noise
        return F.mse_loss(self.net(x_t, t, z).to(noise.dtype), noise)  # fp32 loss under autocast

    @torch.no_grad()
    def sample(
        self,
        z: torch.Tensor,
        generator: torch.Generator | None = None,
        steps: int | None = None,
        noise: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """Deterministic DDIM (``eta = 0``) from ``z`` ``[B, d]``: action chunks ``[B, H+1, A]``.

        Args:
            z: cognition features.
            generator: draws the initial noise (same seed, same actions); the global RNG if None.
            steps: DDIM steps (``config.ddim_steps`` when None).
            noise: the initial noise itself ``[B, H+1, A]`` (overrides ``generator``).
        """
        cfg = self.config
        steps = steps or cfg.ddim_steps
        if noise is None:
            shape = (z.shape[0], cfg.chunk_len, cfg.action_dim)
            gen_device = generator.device if generator is not None else z.device
            noise = torch.randn(shape, generator=generator, device=gen_device)
        return self.ddim(z, noise, steps)

    def ddim(self, z: torch.Tensor, noise: torch.Tensor, steps: int) -> torch.Tensor:
        """The deterministic DDIM loop from the initial ``noise`` ``[B, H+1, A]`` in ``steps``
        steps (pure: what :class:`~ac2vla_rl.models.compiled.CompiledVLA` compiles as one
        graph)."""
        cfg = self.config
        ts = ddim_timesteps(cfg.diffusion_steps, steps)
        x = noise.to(device=z.device, dtype=z.dtype)
        net = self.net
        t_emb = net.t_mlp(
            timestep_embedding(torch.tensor(ts, device=z.device), net.width, dtype=z.dtype)
        )
        mods = net.modulations(net.z_proj(z)[None] + t_emb[:, None])  # [K, B, M]
        for k, t in enumerate(ts):
            eps = net.denoise(x, mods[k])
            ab = self._acp[t]
            ab_prev = self._acp[ts[k + 1]] if k + 1 < len(ts) else 1.0
            # x0 = (x - sqrt(1 - ab) eps) / sqrt(ab), written with few ops (latency at batch 1)
            x0 = torch.add(x, eps, alpha=-math.sqrt(1 - ab)).mul_(1 / math.sqrt(ab))
            if cfg.clip_sample:
                x0 = x0.clamp_(-1.0, 1.0)
                eps = torch.add(x, x0, alpha=-math.sqrt(ab)).mul_(1 / math.sqrt(1 - ab))
            if ab_prev < 1:
                x = torch.add(x0 * math.sqrt(ab_prev), eps, alpha=math.sqrt(1 - ab_prev))
            else:
                x = x0
        return x
