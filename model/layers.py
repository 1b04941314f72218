"""Transformer building blocks shared by the backbone and the heads: attention, MLP, LayerScale, 2D RoPE."""
from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import Tensor, nn


class Mlp(nn.Module):
    """Linear -> GELU -> Linear."""

    def __init__(self, in_features: int, hidden_features: int | None = None, out_features: int | None = None,
                 bias: bool = True) -> None:
        super().__init__()
        self.fc1 = nn.Linear(in_features, hidden_features or in_features, bias=bias)
        self.act = nn.GELU()
        self.fc2 = nn.Linear(hidden_features or in_features, out_features or in_features, bias=bias)

    def forward(self, x: Tensor) -> Tensor:
        h = self.fc1(x)
        if not torch.is_grad_enabled():  # no graph to keep: one hidden activation alive instead of two
            return self.fc2(torch.ops.aten.gelu_(h))
        return self.fc2(self.act(h))


class LayerScale(nn.Module):
    """Per-channel learned scale of a residual branch."""

    def __init__(self, dim: int, init_values: float) -> None:
        super().__init__()
        self.gamma = nn.Parameter(torch.full((dim,), float(init_values)))

    def forward(self, x: Tensor) -> Tensor:
        return x * self.gamma


class Rope2D:
    """2D rotary embedding: the first half of each head's channels rotates with the patch row, the second
    half with the patch column, each with frequencies `base ** (-2i / (head_dim / 2))`.

    `tables(positions, head_dim)` turns integer positions [P, 2] (row, col) into (cos, sin) [P, head_dim];
    `apply(x, cos, sin)` rotates x [..., N, head_dim] where N is a multiple of P (frames repeat).
    """

    def __init__(self, base: float = 100.0) -> None:
        self.base = float(base)

    def tables(self, positions: Tensor, head_dim: int, dtype: torch.dtype = torch.float32) -> tuple[Tensor, Tensor]:
        half = head_dim // 2
        exponents = torch.arange(0, half, 2, device=positions.device).float() / half
        inv_freq = 1.0 / (self.base ** exponents)
        # angles per integer position, computed in fp32 then cast (as the release does)
        n = int(positions.max()) + 1
        angles = torch.outer(torch.arange(n, device=positions.device, dtype=torch.float32), inv_freq).to(dtype)
        angles = torch.cat((angles, angles), dim=-1)
        cos_table, sin_table = angles.cos().to(dtype), angles.sin().to(dtype)
        rows, cols = positions[:, 0], positions[:, 1]
        cos = torch.cat((cos_table[rows], cos_table[cols]), dim=-1)
        sin = torch.cat((sin_table[rows], sin_table[cols]), dim=-1)
        return cos, sin

    @staticmethod
    def apply(x: Tensor, cos: Tensor, sin: Tensor) -> Tensor:
        *lead, n, d = x.shape
        p = cos.shape[0]
        x = x.reshape(*lead, n // p, p, d)
        q = d // 4  # rotate-half within each of the two (row, col) halves
        a, b, c, e = x.split(q, dim=-1)
        rotated = torch.cat((-b, a, -e, c), dim=-1).mul_(sin.to(x.dtype))
        return (x * cos.to(x.dtype)).add_(rotated).reshape(*lead, n, d)


class Attention(nn.Module):
    """Multi-head self-attention through `F.scaled_dot_product_attention`, optional qk-norm and 2D RoPE."""

    def __init__(self, dim: int, num_heads: int, qkv_bias: bool = True, proj_bias: bool = True,
                 qk_norm: bool = False, norm_eps: float = 1e-5) -> None:
        super().__init__()
        self.num_heads = num_heads
        self.head_dim = dim // num_heads
        self.qkv = nn.Linear(dim, dim * 3, bias=qkv_bias)
        self.q_norm = nn.LayerNorm(self.head_dim, eps=norm_eps) if qk_norm else nn.Identity()
        self.k_norm = nn.LayerNorm(self.head_dim, eps=norm_eps) if qk_norm else nn.Identity()
        self.proj = nn.Linear(dim, dim, bias=proj_bias)

    def forward(self, x: Tensor, rope: tuple[Tensor, Tensor] | None = None) -> Tensor:
        b, n, c = x.shape
        q, k, v = self.qkv(x).reshape(b, n, 3, self.num_heads, self.head_dim).permute(2, 0, 3, 1, 4).unbind(0)
        q, k = self.q_norm(q), self.k_norm(k)
        if rope is not None:
            q, k = Rope2D.apply(q, *rope), Rope2D.apply(k, *rope)
        x = F.scaled_dot_product_attention(q, k, v)
        return self.proj(x.transpose(1, 2).reshape(b, n, c))


class Block(nn.Module):
    """Pre-norm transformer block: x + ls1(attn(norm1(x))), then x + ls2(mlp(norm2(x)))."""

    def __init__(self, dim: int, num_heads: int, mlp_ratio: float = 4.0, init_values: float | None = None,
                 qk_norm: bool = False, norm_eps: float = 1e-5) -> None:
        super().__init__()
        self.norm1 = nn.LayerNorm(dim, eps=norm_eps)
        self.attn = Attention(dim, num_heads, qk_norm=qk_norm)
        self.ls1 = LayerScale(dim, init_values) if init_values else nn.Identity()
        self.norm2 = nn.LayerNorm(dim, eps=norm_eps)
        self.mlp = Mlp(dim, int(dim * mlp_ratio))
        self.ls2 = LayerScale(dim, init_values) if init_values else nn.Identity()

    def forward(self, x: Tensor, rope: tuple[Tensor, Tensor] | None = None) -> Tensor:
        x = x + self.ls1(self.attn(self.norm1(x), rope=rope))
        if not torch.is_grad_enabled():  # x is this block's own tensor: add the second branch in place
            return x.add_(self.ls2(self.mlp(self.norm2(x))))
        return x + self.ls2(self.mlp(self.norm2(x)))


class PatchPosition(nn.Module):
    """Where each patch lies, as token features: fixed sine-cosine features of the patch centre's column and row
    relative to the image centre (in patches, so every image size shares one scale; `bands` wavelengths from
    `min_wavelength` to `max_wavelength` patches, geometric) through a learned linear map, zero-initialised.

    RoPE only biases which tokens attend to which; it leaves no position in the values, so without this a
    token that finds its content in another frame cannot carry where it found it (what relative pose needs)."""

    def __init__(self, dim: int, bands: int = 8, min_wavelength: float = 3.0, max_wavelength: float = 96.0) -> None:
        super().__init__()
        ratio = (max_wavelength / min_wavelength) ** (1.0 / max(bands - 1, 1))
        # angular frequencies, radians per patch (a plain list: no buffer to materialise after a meta-device load)
        self.frequency_list = [2 * math.pi / (min_wavelength * ratio ** k) for k in range(bands)]
        self.proj = nn.Linear(4 * bands, dim)
        nn.init.zeros_(self.proj.weight)
        nn.init.zeros_(self.proj.bias)

    @property
    def frequencies(self) -> Tensor:
        return torch.tensor(self.frequency_list, dtype=torch.float32, device=self.proj.weight.device)

    def features(self, rows: int, cols: int) -> Tensor:
        """[rows * cols, 4 * bands] in row-major patch order (the convolution's flatten order)."""
        f = self.frequencies
        y = torch.arange(rows, dtype=f.dtype, device=f.device) - (rows - 1) / 2
        x = torch.arange(cols, dtype=f.dtype, device=f.device) - (cols - 1) / 2
        fx, fy = x[:, None] * f, y[:, None] * f  # [cols, bands], [rows, bands]
        gx = torch.cat((fx.sin(), fx.cos()), -1)[None].expand(rows, cols, -1)
        gy = torch.cat((fy.sin(), fy.cos()), -1)[:, None].expand(rows, cols, -1)
        return torch.cat((gx, gy), -1).reshape(rows * cols, -1)

    def forward(self, rows: int, cols: int) -> Tensor:
        """[rows * cols, dim]"""
        return self.proj(self.features(rows, cols).to(self.proj.weight.dtype))


class ConvPatchEmbed(nn.Module):
    """Patches as one strided convolution: [N, 3, H, W] -> [N, (H/p)*(W/p), dim], plus `PatchPosition` when
    `position` is set (config patch_pos_embed="sincos")."""

    def __init__(self, patch_size: int, dim: int, in_chans: int = 3, position: bool = False) -> None:
        super().__init__()
        self.proj = nn.Conv2d(in_chans, dim, kernel_size=patch_size, stride=patch_size)
        self.position = PatchPosition(dim) if position else None

    def forward(self, x: Tensor) -> Tensor:
        y = self.proj(x)
        tokens = y.flatten(2).transpose(1, 2)
        if self.position is None:
            return tokens
        return tokens + self.position(y.shape[-2], y.shape[-1]).to(tokens.dtype)
