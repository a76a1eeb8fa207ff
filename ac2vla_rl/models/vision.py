"""Vision tokens: a patch embedding trained from scratch with learned 2-D position embeddings,
optionally followed by depthwise-convolution token mixing (``VLAConfig.vision_mixer``).

Examples:
    >>> import torch
    >>> from ac2vla_rl.models import VLAConfig, VisionEncoder
    >>> enc = VisionEncoder(VLAConfig(d_model=32, n_heads=2))
    >>> enc(torch.zeros(2, 3, 84, 84, dtype=torch.uint8)).shape
    torch.Size([2, 100, 32])
"""

from __future__ import annotations

import torch
from torch import nn

from ac2vla_rl.models.config import VLAConfig

__all__ = ["TokenMixer", "VisionEncoder"]


class TokenMixer(nn.Module):
    """One token-mixing block on the ``g x g`` token grid: ``V + W GELU(DWConv(LN(V)))``.

    ``DWConv`` is a depthwise ``k x k`` convolution over the grid (each channel mixes with the
    same channel of its neighbours), ``W`` a ``d x d`` projection initialised to zero, so a new
    block is the identity and can be added to a trained encoder without changing its output.
    Its cost is ``2 N_v d (k^2 + d)`` FLOPs (``vision_flops``).

    Examples:
        >>> import torch
        >>> from ac2vla_rl.models.vision import TokenMixer
        >>> m = TokenMixer(d=8, grid=3, kernel=3)
        >>> v = torch.randn(2, 9, 8)
        >>> torch.equal(m(v), v)  # zero-initialised projection: the identity
        True
    """

    def __init__(self, d: int, grid: int, kernel: int):
        super().__init__()
        self.grid = grid
        self.norm = nn.LayerNorm(d)
        self.conv = nn.Conv2d(d, d, kernel, padding=kernel // 2, groups=d)
        self.proj = nn.Linear(d, d)
        nn.init.zeros_(self.proj.weight)
        nn.init.zeros_(self.proj.bias)

    def forward(self, v: torch.Tensor) -> torch.Tensor:
        b, n, d = v.shape
        h = self.norm(v).transpose(1, 2).reshape(b, d, self.grid, self.grid)
        h = self.conv(h).flatten(2).transpose(1, 2)
        return v + self.proj(nn.functional.gelu(h))


class VisionEncoder(nn.Module):
    """``pixels`` uint8 ``[B, 3, H, W]`` -> vision tokens ``V`` ``[B, N_v, d]``.

    A ``Conv2d`` with kernel = stride = ``patch_size`` embeds each patch; the remainder
    ``image_size % patch_size`` is cropped (centred) first. Learned row and column embeddings
    (``[grid, d]`` each) are added, so token ``i = r * grid + c`` gets ``row[r] + col[c]``.
    Pixels are scaled to ``[-1, 1]`` inside (``x / 127.5 - 1``); float input is taken as
    already in ``[0, 255]``. With ``vision_mixer`` > 0, that many :class:`TokenMixer` blocks
    follow (``mixer``), after the position embeddings are added.

    Examples:
        >>> import torch
        >>> from ac2vla_rl.models import VLAConfig, VisionEncoder
        >>> cfg = VLAConfig(image_size=64, d_model=16, n_heads=2)
        >>> VisionEncoder(cfg)(torch.zeros(3, 64, 64, dtype=torch.uint8)[None]).shape
        torch.Size([1, 64, 16])
    """

    def __init__(self, config: VLAConfig):
        super().__init__()
        self.config = config
        d, g, p = config.d_model, config.grid, config.patch_size
        self.patch = nn.Conv2d(3, d, kernel_size=p, stride=p)
        self.row = nn.Parameter(torch.randn(g, d) * 0.02)
        self.col = nn.Parameter(torch.randn(g, d) * 0.02)
        self.mixer = nn.ModuleList(
            TokenMixer(d, g, config.vision_mixer_kernel) for _ in range(config.vision_mixer)
        )
        used = g * p
        self._crop = ((config.image_size - used) // 2, used)

    def position_embeddings(self) -> torch.Tensor:
        """The ``[N_v, d]`` position embeddings ``row[r] + col[c]``."""
        g = self.config.grid
        return (self.row[:, None, :] + self.col[None, :, :]).reshape(g * g, -1)

    def forward_matmul(self, pixels: torch.Tensor) -> torch.Tensor:
        """:meth:`forward` as one matrix product over the flattened patches instead of a
        convolution (the same function up to float rounding; at batch 1 on a CPU the
        convolution's dispatch costs more than its arithmetic). The compiled path uses it."""
        self._check(pixels)
        start, used = self._crop
        if used != pixels.shape[-1]:
            pixels = pixels[..., start : start + used, start : start + used]
        b, g, p = pixels.shape[0], self.config.grid, self.config.patch_size
        x = pixels.to(self.patch.weight.dtype) / 127.5 - 1.0
        x = x.reshape(b, 3, g, p, g, p).permute(0, 2, 4, 1, 3, 5).reshape(b, g * g, 3 * p * p)
        w = self.patch.weight.reshape(self.patch.out_channels, -1)
        return self.mix(
            torch.addmm(self.patch.bias, x.reshape(b * g * g, -1), w.t()).reshape(b, g * g, -1)
            + self.position_embeddings()
        )

    def mix(self, v: torch.Tensor) -> torch.Tensor:
        """The token-mixing blocks on the embedded tokens ``[B, N_v, d]`` (none: ``v``)."""
        for block in self.mixer:
            v = block(v)
        return v

    def _check(self, pixels: torch.Tensor) -> None:
        if pixels.shape[-3:] != (3, self.config.image_size, self.config.image_size):
            raise ValueError(
                f"pixels of shape {tuple(pixels.shape)}; expected [B, 3, {self.config.image_size}, "
                f"{self.config.image_size}]"
            )

    def forward(self, pixels: torch.Tensor) -> torch.Tensor:
        self._check(pixels)
        start, used = self._crop
        if used != pixels.shape[-1]:
            pixels = pixels[..., start : start + used, start : start + used]
        x = pixels.to(self.patch.weight.dtype) / 127.5 - 1.0
        x = self.patch(x)  # [B, d, g, g]
        return self.mix(x.flatten(2).transpose(1, 2) + self.position_embeddings())
