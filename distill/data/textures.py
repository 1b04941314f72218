"""Procedural textures [h, w, 3] float32 sRGB in [0, 1]; every random choice takes a torch.Generator."""
from __future__ import annotations

import torch
import torch.nn.functional as F


def checker(size: int = 256, squares: int = 8, c0=(0.9, 0.9, 0.85), c1=(0.15, 0.2, 0.3)) -> torch.Tensor:
    """A checkerboard of `squares` x `squares` cells."""
    idx = (torch.arange(size) * squares // size)
    cell = (idx[:, None] + idx[None, :]) % 2
    return torch.where(cell[..., None].bool(), torch.tensor(c1), torch.tensor(c0)).float()


def stripes(size: int = 256, count: int = 10, angle_deg: float = 30.0, c0=(0.85, 0.3, 0.2),
            c1=(0.95, 0.85, 0.6)) -> torch.Tensor:
    """Smooth stripes (a raised cosine) at an angle."""
    y, x = torch.meshgrid(torch.linspace(0, 1, size), torch.linspace(0, 1, size), indexing="ij")
    a = torch.deg2rad(torch.tensor(angle_deg))
    s = 0.5 + 0.5 * torch.cos(2 * torch.pi * count * (x * torch.cos(a) + y * torch.sin(a)))
    return (torch.tensor(c0) * s[..., None] + torch.tensor(c1) * (1 - s[..., None])).float()


def noise(size: int = 256, generator: torch.Generator | None = None, octaves: int = 4,
          base_cells: int = 4, palette: tuple | None = None) -> torch.Tensor:
    """Multi-octave value noise mapped through a two-colour palette (random when not given)."""
    g = generator or torch.Generator().manual_seed(0)
    acc = torch.zeros(1, 1, size, size)
    amp, total = 1.0, 0.0
    for o in range(octaves):
        cells = base_cells * 2 ** o
        grid = torch.rand(1, 1, cells + 1, cells + 1, generator=g)
        acc += amp * F.interpolate(grid, size=(size, size), mode="bicubic", align_corners=True)
        total += amp
        amp *= 0.5
    n = (acc[0, 0] / total).clamp(0, 1)
    n = (n - n.min()) / (n.max() - n.min()).clamp_min(1e-6)
    if palette is None:
        palette = (torch.rand(3, generator=g) * 0.6 + 0.2, torch.rand(3, generator=g) * 0.6 + 0.2)
    c0, c1 = (torch.as_tensor(c, dtype=torch.float32) for c in palette)
    return (c0 * (1 - n[..., None]) + c1 * n[..., None]).clamp(0, 1)
