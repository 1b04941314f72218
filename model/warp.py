"""Backward warping of source images into target cameras by a target depth map (differentiable).

Each target pixel (u, v) with z-depth d is lifted to X = R_t^T (d K_t^-1 [u, v, 1] - t_t) and projected into
every source camera; the source image is sampled there (bilinear, pixel centres at integers, as everywhere in
`model`). The sample is usable when X lies in front of the source camera and inside its image, and visible
when the source's own depth at that pixel agrees with X's depth in that camera (an occluder in front of X
makes the source depth smaller). Gradients flow to the target depth (through the sample positions), to the
source depth, to the images and to the cameras.

`model.nvs.VGGTNVS` (config `nvs_warp`) uses this to put the sources' pixels where its own geometry says
they land, and learns per pixel how much to trust each of them against the colour it generates.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor

from .cameras import _unit_rays_cam

FEATURES = 5  # per source: colour (3), usable (1), depth agreement (1); see WarpResult.features


@dataclass(frozen=True)
class WarpResult:
    """colour [B, T, S, 3, H, W] source samples; usable [B, T, S, H, W] bool (in front, inside the image);
    agreement [B, T, S, H, W] in (-1, 1): tanh((z_source - z_warped) / (tolerance z_warped)), 0 when the
    source's depth confirms the point, negative when the source sees something nearer (occluded), 0 without
    source depth."""

    colour: Tensor
    usable: Tensor
    agreement: Tensor

    def features(self) -> Tensor:
        """[B, T, S, FEATURES, H, W]: colour (0 where unusable), usable, agreement."""
        u = self.usable.to(self.colour.dtype)[:, :, :, None]
        return torch.cat((self.colour * u, u, self.agreement[:, :, :, None] * u), dim=3)


def warp_sources(images: Tensor, K: Tensor, cam_from_world: Tensor, target_K: Tensor,
                 target_cam_from_world: Tensor, target_depth: Tensor, source_depth: Tensor | None = None,
                 tolerance: float = 0.05) -> WarpResult:
    """images [B, S, 3, H, W] with cameras K [B, S, 3, 3], cam_from_world [B, S, 3, 4]; target cameras
    target_K [B, T, 3, 3], target_cam_from_world [B, T, 3, 4] (same frame) and their z-depth target_depth
    [B, T, H, W]; source_depth [B, S, H, W] (optional) for the visibility test -> WarpResult."""
    if images.dim() != 5 or images.shape[2] != 3:
        raise ValueError(f"images must have shape [B, S, 3, H, W], got {list(images.shape)}")
    b, s, _, h, w = images.shape
    t = target_K.shape[1] if target_K.dim() == 4 else -1
    for name, x, shape in (("K", K, (b, s, 3, 3)), ("cam_from_world", cam_from_world, (b, s, 3, 4)),
                           ("target_K", target_K, (b, t, 3, 3)),
                           ("target_cam_from_world", target_cam_from_world, (b, t, 3, 4)),
                           ("target_depth", target_depth, (b, t, h, w))):
        if tuple(x.shape) != shape:
            raise ValueError(f"{name} must have shape {list(shape)}, got {list(x.shape)}")
    if source_depth is not None and tuple(source_depth.shape) != (b, s, h, w):
        raise ValueError(f"source_depth must have shape {[b, s, h, w]}, got {list(source_depth.shape)}")
    if tolerance <= 0:
        raise ValueError(f"tolerance must be > 0, got {tolerance}")
    # world points of the target pixels: [B, T, H, W, 3]
    rays = _unit_rays_cam(target_K, h, w) * target_depth[..., None]
    rt, tt = target_cam_from_world[..., :3], target_cam_from_world[..., 3]
    world = torch.einsum("btji,bthwj->bthwi", rt, rays - tt[:, :, None, None])
    # into every source camera: [B, T, S, H, W, 3]
    rs, ts = cam_from_world[..., :3], cam_from_world[..., 3]
    cam = torch.einsum("bsij,bthwj->btshwi", rs, world) + ts[:, None, :, None, None]
    z = cam[..., 2]
    front = z > 1e-6
    safe_z = torch.where(front, z, torch.ones_like(z))
    pix = torch.einsum("bsij,btshwj->btshwi", K, cam / safe_z[..., None])
    gx = pix[..., 0] * (2.0 / max(w - 1, 1)) - 1.0
    gy = pix[..., 1] * (2.0 / max(h - 1, 1)) - 1.0
    slack_x, slack_y = 1.0 + 0.01 * 2.0 / max(w - 1, 1), 1.0 + 0.01 * 2.0 / max(h - 1, 1)  # 0.01 px of rounding
    usable = front & (gx.abs() <= slack_x) & (gy.abs() <= slack_y)
    grid = torch.stack((gx, gy), dim=-1).clamp(-2.0, 2.0)                  # keep unusable samples finite
    # sample: fold targets into the per-source sampling grid -> [B*S, C, T*H, W]
    g = grid.permute(0, 2, 1, 3, 4, 5).reshape(b * s, t * h, w, 2)
    colour = F.grid_sample(images.reshape(b * s, 3, h, w).to(g.dtype), g, mode="bilinear",
                           padding_mode="border", align_corners=True)
    colour = colour.reshape(b, s, 3, t, h, w).permute(0, 3, 1, 2, 4, 5)      # [B, T, S, 3, H, W]
    if source_depth is None:
        agreement = torch.zeros_like(z)
    else:
        zs = F.grid_sample(source_depth.reshape(b * s, 1, h, w).to(g.dtype), g, mode="bilinear",
                           padding_mode="border", align_corners=True)
        zs = zs.reshape(b, s, t, h, w).transpose(1, 2)
        agreement = torch.tanh((zs - z) / (tolerance * safe_z.abs()))
        agreement = torch.where(usable, agreement, torch.zeros_like(agreement))
    return WarpResult(colour, usable, agreement)
