"""Clipping distances from the scene's extent: one rule for GLRenderer and MitsubaRenderer, so that both hit the
same surfaces."""
from __future__ import annotations

import numpy as np
import torch

from .scene import Scene


def near_far_many(vertices: np.ndarray, cam_from_world: np.ndarray, near: float | None = None,
                  far: float | None = None) -> tuple[np.ndarray, np.ndarray]:
    """near, far [N] along z for cam_from_world [N, 3, 4] and the scene's vertices [V, 3] (float64): far = 1.01 x
    the largest vertex z, near = max(0.99 x the smallest, 1e-4 x far), so geometry closer than near is clipped;
    a `near` / `far` given is kept. far is 0 where everything lies behind the camera (or there is no vertex)."""
    N = len(cam_from_world)
    if near is not None and far is not None:
        return np.full(N, float(near)), np.full(N, float(far))
    if not len(vertices):
        return np.zeros(N), np.zeros(N)
    x, y, zw = np.ascontiguousarray(np.asarray(vertices, np.float64).T)  # [V] each: rows that stay in cache
    zmin, zmax = np.empty(N), np.empty(N)
    z, t = np.empty(len(x)), np.empty(len(x))
    for i, (e0, e1, e2, e3) in enumerate(np.asarray(cam_from_world, np.float64)[:, 2]):  # z = row 2 . (x, 1)
        np.multiply(x, e0, out=z)  # ((x e0 + y e1) + z e2) + e3, one rounding per operation
        z += np.multiply(y, e1, out=t)
        z += np.multiply(zw, e2, out=t)
        z += e3
        zmin[i], zmax[i] = z.min(), z.max()
    f = np.full(N, float(far)) if far is not None else 1.01 * zmax
    behind = f <= 0
    n = np.full(N, float(near)) if near is not None else np.maximum(0.99 * zmin, 1e-4 * f)
    f = np.where(f <= n, n * 1.01 + 1e-6, f)
    return n, np.where(behind, 0.0, f)


def near_far(scene: Scene, cam_from_world: torch.Tensor, near: float | None = None,
             far: float | None = None) -> tuple[float, float] | None:
    """near_far_many for one camera (cam_from_world [3, 4]) of `scene`'s meshes with faces; None when there is no
    such mesh or everything lies behind the camera."""
    vs = [m.vertices.detach().cpu().double().numpy() for m in scene.meshes if m.num_faces > 0]
    if not vs and not (near is not None and far is not None):
        return None
    v = np.concatenate(vs) if vs else np.zeros((0, 3))
    n, f = near_far_many(v, cam_from_world.detach().cpu().double().numpy()[None], near, far)
    return None if f[0] <= 0 else (float(n[0]), float(f[0]))
