"""Image metrics shared by evaluation, reports and benchmarks (no gradients; losses live in distill.losses)."""
from __future__ import annotations

import torch


def psnr(a: torch.Tensor, b: torch.Tensor, mask: torch.Tensor | None = None) -> float:
    """PSNR (dB, peak 1) of images a, b [..., H, W, C] in [0, 1], over the pixels of mask [..., H, W] (None: all);
    nan when the mask selects nothing."""
    d = (a.detach().float() - b.detach().float()) ** 2
    if mask is not None:
        if not mask.any():
            return float("nan")
        d = d[mask]
    return float(-10 * torch.log10(d.mean().clamp_min(1e-10)))
