"""What every backend returns."""
from __future__ import annotations

from dataclasses import dataclass

import torch


@dataclass(frozen=True)
class RenderResult:
    """Renderer outputs as torch float32 tensors (bool for mask); batched cameras add a leading [N].

    rgb: [H, W, 3] sRGB in [0, 1]. depth: [H, W] z along the optical axis, 0 where nothing was hit.
    mask: [H, W] bool hit mask at pixel centres. normal: [H, W, 3] unit world-space shading normal, 0 off the mask
    (None where the render was asked to leave it out: GLRenderer.render(normals=False)).
    channel: [H, W] an extra value rendered in the same pass (GLRenderer.render(channel=...)), else None.
    """

    rgb: torch.Tensor
    depth: torch.Tensor
    mask: torch.Tensor
    normal: torch.Tensor | None
    channel: torch.Tensor | None = None

    def __getitem__(self, i) -> "RenderResult":
        return RenderResult(*(None if t is None else t[i] for t in (self.rgb, self.depth, self.mask, self.normal,
                                                                    self.channel)))
