"""Small textured scenes with exact ground truth (unlit, so a render shows the texture as is) for tests and benches."""
from __future__ import annotations

import torch

from renderers import Camera, Material, Mesh, Scene
from renderers import primitives

from .data.textures import checker, noise


def box_over_ground(texture_size: int = 256, gap: float = 0.5, seed: int = 0) -> Scene:
    """A unit box floating `gap` above a 4 x 4 ground plane at z = 0, both textured, unlit."""
    g = torch.Generator().manual_seed(seed)
    v, f, uv = primitives.grid_plane(size=(4.0, 4.0), n=8)
    ground = Mesh(v, f, uv=uv, texture=checker(texture_size, 8), material=Material.unlit(), name="ground")
    v, f, uv = primitives.box(size=(1.0, 1.0, 1.0), center=(0.0, 0.0, 0.5 + gap))
    tex = 0.5 * noise(texture_size, generator=g, base_cells=3) + 0.5 * checker(texture_size, 4, (0.9, 0.5, 0.2),
                                                                              (0.2, 0.4, 0.8))
    box = Mesh(v, f, uv=uv, texture=tex, material=Material.unlit(), name="box")
    return Scene(meshes=[ground, box], background=(0.0, 0.0, 0.0))


def orbit_cameras(n: int, size: int = 256, radius: float = 4.5, elevation_deg: float = 35.0,
                  start_deg: float = 0.0) -> Camera:
    return Camera.orbit(n, radius, elevation_deg=elevation_deg, target=(0.0, 0.0, 0.5), start_deg=start_deg,
                        fov_x_deg=50.0, width=size, height=size)
