"""A zoo of small scenes, one per light-transport effect, for verifying the effect planner."""
from __future__ import annotations

import torch

from renderers import Camera, Light, Material, Mesh, Scene
from renderers import primitives as prim

from ..errors import DistillError
from .textures import checker, noise

ZOO = ("unlit", "convex_point", "occluders", "cornell", "glossy", "glass")


def _ground(size=4.0, tex=None):
    v, f, uv = prim.grid_plane((size, size), n=2)
    return Mesh(v, f, uv=uv, texture=tex if tex is not None else checker(128, 8, (0.8, 0.8, 0.75), (0.3, 0.3, 0.35)),
                name="ground")


def _sphere(material, radius=0.5, center=(0.0, 0.0, 0.5), tex=True):
    v, f, uv = prim.uv_sphere(radius, center, rings=32, segments=64)
    t = noise(64, torch.Generator().manual_seed(1), octaves=2) if tex else None
    return Mesh(v, f, uv=uv if tex else None, texture=t, material=material, name="sphere")


def cornell_box() -> Scene:
    """Unit box open towards -y: white floor/ceiling/back, red left, green right, an area light under the ceiling."""
    white, red, green = (0.75, 0.75, 0.75), (0.75, 0.12, 0.1), (0.12, 0.6, 0.12)
    meshes = []
    walls = [  # (center, normal (pointing inside), color)
        ((0.0, 0.0, 0.0), (0.0, 0.0, 1.0), white), ((0.0, 0.0, 2.0), (0.0, 0.0, -1.0), white),
        ((0.0, 1.0, 1.0), (0.0, -1.0, 0.0), white), ((-1.0, 0.0, 1.0), (1.0, 0.0, 0.0), red),
        ((1.0, 0.0, 1.0), (-1.0, 0.0, 0.0), green)]
    for i, (c, n, col) in enumerate(walls):
        rect = Light.area(c, n, (2.0, 2.0))
        v, f = rect.rectangle()
        meshes.append(Mesh(v, f, material=Material.diffuse(col), name=f"wall{i}"))
    v, f, _ = prim.box((0.6, 0.6, 1.2), (-0.35, 0.35, 0.6))
    meshes.append(Mesh(v, f, material=Material.diffuse(white), name="tall_box"))
    v, f, _ = prim.box((0.6, 0.6, 0.6), (0.4, -0.2, 0.3))
    meshes.append(Mesh(v, f, material=Material.diffuse(white), name="short_box"))
    return Scene(meshes, [Light.area((0.0, 0.0, 1.98), (0.0, 0.0, -1.0), (0.5, 0.5), (30.0, 30.0, 30.0))])


def zoo_scene(name: str, size: int = 64) -> tuple[Scene, Camera]:
    """One scene of the zoo and a camera looking at it."""
    if name == "unlit":
        s = _sphere(Material.unlit())
        g = _ground()
        g.material = Material.unlit()
        scene = Scene([s, g])
    elif name == "convex_point":
        scene = Scene([_sphere(Material.diffuse())], [Light.point((2.0, -2.0, 2.5), (20.0, 20.0, 20.0))])
    elif name == "occluders":
        scene = Scene([_sphere(Material.diffuse(), 0.4, (0.0, 0.0, 0.9)), _ground()],
                      [Light.point((0.5, -0.5, 3.0), (25.0, 25.0, 25.0))])
    elif name == "cornell":
        cam = Camera.look_at([0.0, -2.6, 1.0], [0.0, 0.0, 1.0], fov_x_deg=45, width=size, height=size)
        return cornell_box(), cam
    elif name == "glossy":
        scene = Scene([_sphere(Material.rough_conductor(0.1), tex=False), _ground()],
                      [Light.point((1.5, -1.5, 3.0), (20.0, 20.0, 20.0)), Light.environment((0.3, 0.3, 0.35))])
    elif name == "glass":
        scene = Scene([_sphere(Material.rough_dielectric(0.05), tex=False), _ground()],
                      [Light.area((0.0, 0.0, 3.0), (0.0, 0.0, -1.0), (1.5, 1.5), (8.0, 8.0, 8.0)),
                       Light.environment((0.2, 0.2, 0.2))])
    else:
        raise DistillError(f"zoo scene {name!r}: choose from {', '.join(ZOO)}")
    cam = Camera.look_at([0.0, -2.4, 1.4], [0.0, 0.0, 0.4], fov_x_deg=45, width=size, height=size)
    return scene, cam
