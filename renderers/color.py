"""sRGB <-> linear light (IEC 61966-2-1), differentiable and guarded."""
import torch


def srgb_to_linear(x: torch.Tensor) -> torch.Tensor:
    """Any shape; values clamped to [0, 1]. Differentiable."""
    x = x.clamp(0.0, 1.0)
    return torch.where(x <= 0.04045, x / 12.92, ((x + 0.055) / 1.055).clamp_min(1e-12) ** 2.4)


def linear_to_srgb(x: torch.Tensor) -> torch.Tensor:
    """Any shape; values clamped to [0, 1]. Differentiable (the power is guarded away from 0)."""
    x = x.clamp(0.0, 1.0)
    return torch.where(x <= 0.0031308, 12.92 * x, 1.055 * x.clamp_min(0.0031308) ** (1 / 2.4) - 0.055)
