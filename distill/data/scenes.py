"""A seeded generator of procedural scenes: a textured ground with boxes, spheres, cylinders, tori and blobs (z up)."""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Literal

import torch

from renderers import Camera, Light, Material, Mesh, Scene
from renderers import primitives as prim

from ..errors import DistillError
from . import textures

SHAPES = ("box", "sphere", "cylinder", "torus", "blob")


@dataclass
class ProceduralScene:
    """A scene with what rigs need to frame it: `center` [3] and `radius` of the objects' bounding sphere."""

    scene: Scene
    center: torch.Tensor
    radius: float
    seed: int
    shapes: list[str] = field(default_factory=list)

    def orbit(self, n: int, width: int = 128, height: int = 128, elevation_deg: float = 30.0,
              fov_x_deg: float = 50.0, start_deg: float = 0.0, distance: float | None = None) -> Camera:
        """Object-centric orbit framing the objects."""
        d = distance or self.radius / math.sin(math.radians(fov_x_deg) / 2) * 1.1
        return Camera.orbit(n, d, elevation_deg=elevation_deg, target=self.center.tolist(), start_deg=start_deg,
                            fov_x_deg=fov_x_deg, width=width, height=height)

    def forward_facing(self, n: int, width: int = 128, height: int = 128, fov_x_deg: float = 55.0) -> Camera:
        """LLFF-style rig: cameras on a small disc in front of the objects, all looking at them."""
        d = self.radius / math.sin(math.radians(fov_x_deg) / 2) * 1.2
        c = self.center + torch.tensor([d * 0.8, 0.0, d * 0.6])
        return Camera.forward_facing(n, c.tolist(), self.center.tolist(), spread=0.15 * d, fov_x_deg=fov_x_deg,
                                     width=width, height=height)


def _texture(kind: str, g: torch.Generator, size: int) -> torch.Tensor:
    if kind == "checker":
        c0 = (torch.rand(3, generator=g) * 0.5 + 0.5).tolist()
        c1 = (torch.rand(3, generator=g) * 0.4).tolist()
        return textures.checker(size, int(torch.randint(4, 12, (1,), generator=g)), c0, c1)
    if kind == "stripes":
        c0 = (torch.rand(3, generator=g) * 0.8 + 0.1).tolist()
        c1 = (torch.rand(3, generator=g) * 0.8 + 0.1).tolist()
        return textures.stripes(size, int(torch.randint(4, 14, (1,), generator=g)),
                                float(torch.rand(1, generator=g) * 180), c0, c1)
    return textures.noise(size, g)


def _blob(g: torch.Generator, radius: float, center):
    v, f, uv = prim.uv_sphere(1.0, (0.0, 0.0, 0.0), rings=32, segments=64)
    disp = torch.zeros(v.shape[0])
    for _ in range(4):
        k = torch.randn(3, generator=g) * 2.5
        phase = torch.rand(1, generator=g) * 2 * math.pi
        disp += 0.06 * torch.sin(v @ k + phase)
    return v * (radius * (1 + disp))[:, None] + torch.tensor(center, dtype=torch.float32), f, uv


def make_scene(seed: int, *, num_objects: int | None = None, texture_size: int = 256,
               materials: Literal["diffuse", "mixed"] = "diffuse", glossy: bool = False, glass: bool = False,
               lights: Literal["point", "area", "environment", "mixed"] = "mixed",
               unlit: bool = False, ground: bool = True) -> ProceduralScene:
    """A seeded scene: `num_objects` (default 2-4) shapes on a ground plane, procedural textures.

    glossy / glass turn one object into a rough conductor / rough dielectric; `unlit` gives every mesh
    Material.unlit() (the colour as is, for exact backend comparisons). Same seed, same scene.
    """
    if num_objects is not None and not 1 <= num_objects <= 12:
        raise DistillError(f"num_objects: expected 1 to 12, got {num_objects}")
    g = torch.Generator().manual_seed(int(seed))
    n = int(torch.randint(2, 5, (1,), generator=g)) if num_objects is None else num_objects
    meshes, shapes, placed = [], [], []
    for i in range(n):
        shape = SHAPES[int(torch.randint(0, len(SHAPES), (1,), generator=g))]
        r = float(0.25 + 0.2 * torch.rand(1, generator=g))
        for _ in range(100):  # rejection-sample a position that does not overlap earlier objects
            xy = (torch.rand(2, generator=g) * 2 - 1) * 1.1
            if all((xy - p).norm() > r + q + 0.05 for p, q in placed):
                break
        placed.append((xy, r))
        x, y = float(xy[0]), float(xy[1])
        if shape == "box":
            s = (r * 1.5, r * float(1.0 + 0.6 * torch.rand(1, generator=g)), r * 1.5)
            v, f, uv = prim.box(s, (x, y, s[2] / 2))
            yaw = float(torch.rand(1, generator=g)) * math.pi
            c, sn = math.cos(yaw), math.sin(yaw)
            Rz = torch.tensor([[c, -sn, 0.0], [sn, c, 0.0], [0.0, 0.0, 1.0]])
            ctr = torch.tensor([x, y, 0.0])
            v = (v - ctr) @ Rz.T + ctr
        elif shape == "sphere":
            v, f, uv = prim.uv_sphere(r, (x, y, r), rings=24, segments=48)
        elif shape == "cylinder":
            h = r * float(1.5 + torch.rand(1, generator=g))
            v, f, uv = prim.cylinder(r * 0.8, h, (x, y, h / 2), segments=40)
        elif shape == "torus":
            v, f, uv = prim.torus(r * 0.8, r * 0.3, (x, y, r * 0.3), rings=40, segments=20)
        else:
            v, f, uv = _blob(g, r, (x, y, r))
            v[:, 2] = v[:, 2].clamp_min(0.0)
        tex_kind = ("checker", "stripes", "noise")[int(torch.randint(0, 3, (1,), generator=g))]
        tex = _texture(tex_kind, g, texture_size)
        mat = Material.unlit() if unlit else Material.diffuse()
        meshes.append(Mesh(v, f, uv=uv, texture=tex, material=mat, name=f"{shape}{i}"))
        shapes.append(shape)
    if not unlit:
        k = 0
        if glossy:
            meshes[k].material = Material.rough_conductor(roughness=0.15)
            k += 1
        if glass and k < len(meshes):
            meshes[k].material = Material.rough_dielectric(roughness=0.05)
    allv = torch.cat([m.vertices for m in meshes])
    lo, hi = allv.amin(0), allv.amax(0)
    center = (lo + hi) / 2
    radius = float((allv - center).norm(dim=-1).max())
    if ground:
        gv, gf, guv = prim.grid_plane((6.0, 6.0), (0.0, 0.0, 0.0), n=4)
        gtex = textures.checker(texture_size, 12, (0.8, 0.78, 0.72), (0.35, 0.33, 0.3))
        meshes.append(Mesh(gv, gf, uv=guv, texture=gtex, material=Material.unlit() if unlit else Material.diffuse(),
                           name="ground"))
    light_list = []
    if not unlit:
        kind = lights if lights != "mixed" else ("point", "area", "environment")[int(torch.randint(0, 3, (1,), generator=g))]
        az = float(torch.rand(1, generator=g)) * 2 * math.pi
        pos = (3.0 * math.cos(az), 3.0 * math.sin(az), 4.0)
        if kind == "point":
            light_list.append(Light.point(pos, (40.0, 40.0, 40.0)))
        elif kind == "area":
            n_dir = tuple(-p for p in pos)
            light_list.append(Light.area(pos, n_dir, (1.5, 1.5), (12.0, 12.0, 12.0)))
        light_list.append(Light.environment((0.25, 0.27, 0.3)))
    return ProceduralScene(Scene(meshes, light_list, background=(0.0, 0.0, 0.0)), center, radius, int(seed), shapes)
