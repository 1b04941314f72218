"""Clipping distances from the scene's extent: one rule for GLRenderer and MitsubaRenderer, so that both hit the
same surfaces."""
from __future__ import annotations

import torch

from .scene import Scene


def near_far(scene: Scene, cam_from_world: torch.Tensor, near: float | None = None,
             far: float | None = None) -> tuple[float, float] | None:
    """(near, far) along z for one camera (cam_from_world [3, 4]): far = 1.01 * the largest vertex z, near =
    max(0.99 * the smallest, 1e-4 * far), so geometry closer than near is clipped; a `near` / `far` given is
    kept. None when no mesh has faces or everything lies behind the camera."""
    if near is not None and far is not None:
        return near, far
    vs = [m.vertices.detach().cpu().double() for m in scene.meshes if m.num_faces > 0]
    if not vs:
        return None
    E = cam_from_world.detach().cpu().double()
    z = torch.cat(vs) @ E[2, :3] + E[2, 3]  # [V]
    far = far if far is not None else 1.01 * float(z.max())
    if far <= 0:
        return None  # everything is behind the camera
    near = near if near is not None else max(0.99 * float(z.min()), 1e-4 * far)
    if far <= near:
        far = near * 1.01 + 1e-6
    return near, far
