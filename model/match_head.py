"""Match head: per-pixel descriptors for dense correspondence between the views VGGT sees.

MASt3R's recipe, sized for the tiny model: a DPT feature head reads the aggregator's patch tokens (which have
attended across all views, so a descriptor knows which of the other views' content it meets) and a small dilated
CNN reads the image itself at full resolution (what a 14-px token cannot say: where inside its patch an edge
lies). A 1x1 MLP mixes the two into `dim` channels, normalised to unit length, so that the dot product of two
descriptors is their cosine similarity. Training (distill.correspondence) pulls the descriptor of a pixel towards
the one of the pixel that sees the same surface point in another view and away from every other pixel there
(InfoNCE over the whole image), supervised by exact correspondences from rendered depth and cameras.

The head is separate from `model.VGGT` (its weights ship in their own file beside the model's), reads the layers
`VGGT.aggregator` returns, and never changes what the other heads compute.
"""
from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from .config import VGGTConfig
from .dpt_head import DPTHead
from .errors import ShapeError


class MatchHead(nn.Module):
    """descriptors = normalise(MLP([DPT(tokens), CNN(image)])): [B, S, dim, H, W], unit length per pixel.

    `dim`: descriptor channels; `local`: channels of the image CNN (a 3x3 convolution at full resolution, then three
    at half resolution upsampled back: full-resolution detail beside a 15-px receptive field; measured 2.5x faster
    on the CPU than four dilated full-resolution convolutions of the same reach); the DPT branch has the model's `dpt_features` channels and reads
    its `dpt_layers`. `log_temperature` is the learned InfoNCE temperature (kept with the weights so that
    matching uses the sharpness it was trained with)."""

    def __init__(self, config: VGGTConfig, dim: int = 32, local: int = 24) -> None:
        super().__init__()
        c = config
        self.dim, self.local_channels = dim, local
        self.context = DPTHead(2 * c.embed_dim, patch_size=c.patch_size, features=c.dpt_features,
                               out_channels=c.dpt_out_channels, layers=c.dpt_layers, pos_embed=False,
                               feature_only=True, down_ratio=1, chunk_frames=c.dpt_chunk_frames)
        fine = max(8, local * 2 // 3)
        self.fine = nn.Conv2d(3, fine, 3, padding=1)
        self.coarse = nn.Sequential(nn.Conv2d(fine, local, 3, stride=2, padding=1), nn.ReLU(),
                                    nn.Conv2d(local, local, 3, padding=1), nn.ReLU(),
                                    nn.Conv2d(local, local, 3, padding=1), nn.ReLU())
        hidden = 2 * dim
        self.mix = nn.Sequential(nn.Conv2d(c.dpt_features + fine + local, hidden, 1), nn.ReLU(),
                                 nn.Conv2d(hidden, dim, 1))
        self.log_temperature = nn.Parameter(torch.tensor(-2.5))  # exp(-2.5) ~ 0.08

    @property
    def temperature(self) -> Tensor:
        return self.log_temperature.exp().clamp(1e-3, 1.0)

    def forward(self, layers: list[Tensor | None], images: Tensor, patch_start_idx: int) -> Tensor:
        """layers: `VGGT.aggregator` outputs, each [B, S, P, 2C] (the DPT layers present); images [B, S, 3, H, W] in
        [0, 1], H and W multiples of the patch size. Returns descriptors [B, S, dim, H, W] (fp32, unit norm)."""
        if images.dim() != 5 or images.shape[2] != 3:
            raise ShapeError(f"images must be [B, S, 3, H, W], got {list(images.shape)}")
        b, s, _, h, w = images.shape
        ctx = self.context(layers, images, patch_start_idx)                         # [B, S, F, H, W]
        fine = F.relu(self.fine(images.reshape(b * s, 3, h, w).float() * 2.0 - 1.0))   # [B*S, F, H, W]
        coarse = F.interpolate(self.coarse(fine), size=(h, w), mode="bilinear", align_corners=False)
        x = torch.cat((ctx.reshape(b * s, -1, h, w), fine, coarse), dim=1)
        d = F.normalize(self.mix(x), dim=1, eps=1e-6)
        return d.reshape(b, s, self.dim, h, w)
