"""A seeded generator of procedural scenes: a textured ground with boxes, spheres, cylinders, tori and blobs (z up)."""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Literal

import torch

from renderers import Camera, Light, Material, Mesh, Scene, look_at_matrix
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

    def framing_distance(self, fov_x_deg, width: int = 128, height: int = 128) -> torch.Tensor:
        """The distance `orbit` frames the objects' bounding sphere from, for one fov or a tensor of fovs
        (degrees); with a non-square image the narrower of the horizontal and vertical fields of view decides."""
        half = torch.deg2rad(torch.as_tensor(fov_x_deg, dtype=torch.float32)) / 2
        half = torch.minimum(half, torch.atan(torch.tan(half) * height / width))
        return self.radius / torch.sin(half) * 1.1

    def varied(self, n: int, width: int = 128, height: int = 128, generator: torch.Generator | None = None, *,
               elevation_deg: tuple[float, float] = (5.0, 60.0), fov_x_deg: tuple[float, float] = (40.0, 65.0),
               distance_factor: tuple[float, float] = (0.85, 1.4), jitter: float = 0.3,
               min_separation_deg: float = 10.0, margin: float = 0.02, azimuth_span_deg: float = 360.0) -> Camera:
        """A random object-centric rig that teaches pose: `n` upright (z-up) cameras in random order.

        Per camera, from `generator` (default `rig_generator(self.seed)`): elevation uniform in `elevation_deg`
        and azimuth uniform in [0, 360) (rejection-sampled so no two viewing directions from the centre are
        closer than `min_separation_deg`; with `azimuth_span_deg` < 360, uniform in [a0, a0 + span) for one
        a0 per rig drawn first: narrower baselines, views that overlap more), horizontal fov uniform in `fov_x_deg` (K per camera, square pixels),
        a look-at point uniform in a ball of `jitter` x radius around `center`, and a distance from `center`
        uniform in `distance_factor` x `framing_distance(fov)`, raised at the near end where needed so every
        object vertex stays inside the image by `margin` x its size (the near end of 0.85 is below what
        fits the whole bounding sphere, 1/1.1 of the framing distance, but usually fits the objects).
        The views come out in a seeded random permutation.
        """
        if n < 1:
            raise DistillError(f"varied: n is {n}; pass at least 1 view")
        for name, (lo, hi), lim, eg in (("elevation_deg", elevation_deg, (-90.0, 90.0), (5, 60)),
                                        ("fov_x_deg", fov_x_deg, (0.0, 180.0), (40, 65)),
                                        ("distance_factor", distance_factor, (0.0, math.inf), (0.85, 1.4))):
            if not lim[0] < lo <= hi < lim[1]:
                raise DistillError(f"{name}: ({lo}, {hi}) is not a range MIN <= MAX inside the open interval "
                                   f"{lim}; pass e.g. {name}={eg}")
        if not 0 < azimuth_span_deg <= 360:
            raise DistillError(f"azimuth_span_deg: {azimuth_span_deg} is outside (0, 360]; pass e.g. 90")
        if not 0 <= jitter < 1:
            raise DistillError(f"jitter: {jitter} is outside [0, 1); pass a fraction of the scene radius such as 0.3")
        g = rig_generator(self.seed) if generator is None else generator
        # viewing directions (centre -> camera): the first candidate of 64 that keeps its distance, else the best
        el_lo, el_hi = math.radians(elevation_deg[0]), math.radians(elevation_deg[1])
        max_cos = math.cos(math.radians(min_separation_deg))
        dirs: list[torch.Tensor] = []
        span = math.radians(azimuth_span_deg)
        a0 = float(torch.rand((), generator=g)) * 2 * math.pi if azimuth_span_deg < 360 else 0.0  # 360: no draw
        for _ in range(n):
            az = a0 + torch.rand(64, generator=g) * span
            el = el_lo + (el_hi - el_lo) * torch.rand(64, generator=g)
            cand = torch.stack([el.cos() * az.cos(), el.cos() * az.sin(), el.sin()], dim=-1)
            if dirs:
                cos = (cand @ torch.stack(dirs).T).amax(dim=1)
                ok = (cos <= max_cos).nonzero()
                k = int(ok[0]) if len(ok) else int(cos.argmin())
            else:
                k = 0
            dirs.append(cand[k])
        u = torch.stack(dirs)                                                          # [n, 3]
        fov = fov_x_deg[0] + (fov_x_deg[1] - fov_x_deg[0]) * torch.rand(n, generator=g)  # [n] degrees
        K = torch.stack([Camera.intrinsics(float(f), width, height) for f in fov])      # [n, 3, 3]
        v = torch.randn(n, 3, generator=g)
        j = v / v.norm(dim=-1, keepdim=True).clamp_min(1e-12) * (
            jitter * self.radius * torch.rand(n, 1, generator=g) ** (1 / 3))            # [n, 3] in the ball
        target = self.center + j
        frame = self.framing_distance(fov, width, height)                              # [n]
        half = torch.minimum(torch.deg2rad(fov) / 2, torch.atan(torch.tan(torch.deg2rad(fov) / 2) * height / width))
        # from this distance on, the bounding sphere seen around the jittered axis fits inside the narrower
        # fov less the margin: asin(r/d) + asin(|j|/d) <= asin((r + |j|)/d) <= that half-angle
        inner = torch.atan(torch.tan(half) * (1 - 2 * margin))
        sphere_fit = (self.radius + j.norm(dim=-1)) / torch.sin(inner)
        near = self._objects_fit(u, target, K, width, height, margin, sphere_fit)
        lo = torch.maximum(distance_factor[0] * frame, near)
        hi = torch.maximum(distance_factor[1] * frame, lo)
        dist = lo + (hi - lo) * torch.rand(n, generator=g)
        eye = self.center + dist[:, None] * u
        cams = Camera.look_at(eye, target, (0.0, 0.0, 1.0), width=width, height=height, K=K)
        perm = torch.randperm(n, generator=g)
        return Camera(cams.K[perm], cams.cam_from_world[perm], width, height)

    def _objects_fit(self, u, target, K, width, height, margin, far, steps: int = 24) -> torch.Tensor:
        """Per camera, about the smallest distance along `u` [n, 3] from `center` at which every object vertex
        projects inside the image by `margin`, looking at `target` [n, 3]; `far` [n] must fit (it is returned
        where nothing nearer does)."""
        objs = [m.vertices for m in self.scene.meshes if m.name != "ground"]
        if not objs:
            return far
        pts = torch.cat(objs)
        try:  # a convex set is inside the frustum (an intersection of half-spaces) iff its hull's vertices are
            from scipy.spatial import ConvexHull
            pts = pts[torch.as_tensor(ConvexHull(pts.double().numpy()).vertices)]
        except Exception:  # degenerate (flat) point sets: test every vertex
            pass
        mx, my = margin * width, margin * height
        up = torch.tensor([0.0, 0.0, 1.0]).expand_as(u)

        def fits(d):  # Camera.look_at + Camera.project, written out elementwise (small ops stay single-threaded)
            E = look_at_matrix(self.center + d[:, None] * u, target, up)                     # [n, 3, 4]
            x, y, z = (E[:, k, 0, None] * pts[:, 0] + E[:, k, 1, None] * pts[:, 1] + E[:, k, 2, None] * pts[:, 2]
                       + E[:, k, 3, None] for k in range(3))                                # [n, P] each
            zs = z.clamp_min(1e-9)
            px = K[:, 0, 0, None] * x / zs + K[:, 0, 1, None] * y / zs + K[:, 0, 2, None]
            py = K[:, 1, 1, None] * y / zs + K[:, 1, 2, None]
            return ((z > 0) & (px >= -0.5 + mx) & (px <= width - 0.5 - mx)
                    & (py >= -0.5 + my) & (py <= height - 0.5 - my)).all(dim=1)

        lo, hi = torch.full_like(far, self.radius), far.clone()  # inside the bounding sphere never fits
        for _ in range(steps):
            mid = (lo + hi) / 2
            ok = fits(mid)
            hi, lo = torch.where(ok, mid, hi), torch.where(ok, lo, mid)
        return hi

    def forward_facing(self, n: int, width: int = 128, height: int = 128, fov_x_deg: float = 55.0) -> Camera:
        """LLFF-style rig: cameras on a small disc in front of the objects, all looking at them."""
        d = self.radius / math.sin(math.radians(fov_x_deg) / 2) * 1.2
        c = self.center + torch.tensor([d * 0.8, 0.0, d * 0.6])
        return Camera.forward_facing(n, c.tolist(), self.center.tolist(), spread=0.15 * d, fov_x_deg=fov_x_deg,
                                     width=width, height=height)


GROUND_SEED_OFFSET = 3_000_017  # make_scene(ground_texture="noise")'s ground draws apart from the scene's own


def ground_noise(seed: int, size: int = 256) -> torch.Tensor:
    """The aperiodic ground of make_scene(seed, ground_texture="noise"): 5-octave value noise (features from
    about 0.75 m down to a few cm on the 6 m ground), histogram-equalised (a sum of octaves bunches around
    its mean; ranks spread it evenly, for contrast at every scale), between a dark and a light colour of
    random hue: [size, size, 3] float32 sRGB in [0, 1], as distill.data.textures gives."""
    g = torch.Generator().manual_seed(int(seed) + GROUND_SEED_OFFSET)
    light = torch.rand(3, generator=g) * 0.3 + 0.6
    dark = torch.rand(3, generator=g) * 0.25 + 0.1
    n = textures.noise(size, g, octaves=5, base_cells=8, palette=((0.0,) * 3, (1.0,) * 3))[..., 0]
    rank = torch.empty(n.numel())
    rank[n.flatten().argsort(stable=True)] = torch.linspace(0.0, 1.0, n.numel())
    t = rank.view(size, size, 1)
    return (dark * (1 - t) + light * t).float()


RIG_SEED_OFFSET = 1_000_003  # rig_generator(seed) draws independently of make_scene(seed)'s own generator


def rig_generator(seed: int) -> torch.Generator:
    """The generator a scene's random camera rig (and its view count) draws from: seeded by the scene seed
    plus RIG_SEED_OFFSET, so it does not repeat make_scene's draws."""
    return torch.Generator().manual_seed(int(seed) + RIG_SEED_OFFSET)


def draw_view_count(generator: torch.Generator, min_views: int, max_views: int) -> int:
    """A scene's number of views, uniform in [min_views, max_views]; no draw when they are equal."""
    if not 1 <= min_views <= max_views:
        raise DistillError(f"min_views, max_views: ({min_views}, {max_views}) is not 1 <= MIN <= MAX; "
                           "pass e.g. --min-views 2 --views 8")
    if min_views == max_views:
        return max_views
    return int(torch.randint(min_views, max_views + 1, (1,), generator=generator))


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


def draw_lights(g: torch.Generator, lights: str = "mixed", scale: float = 1.0) -> list[Light]:
    """The procedural scenes' lighting, drawn from `g`: a point or area light (or none) at a random azimuth,
    3 x `scale` out and 4 x `scale` up, and a dim environment; `lights` = point | area | environment | mixed
    (one of the three, drawn). Intensities grow with scale**2, so a scaled scene is lit alike."""
    if lights not in ("point", "area", "environment", "mixed"):
        raise DistillError(f"lights: {lights!r} is not one of point, area, environment, mixed")
    kind = lights if lights != "mixed" else ("point", "area", "environment")[int(torch.randint(0, 3, (1,), generator=g))]
    az = float(torch.rand(1, generator=g)) * 2 * math.pi
    pos = (3.0 * scale * math.cos(az), 3.0 * scale * math.sin(az), 4.0 * scale)
    out = []
    if kind == "point":
        out.append(Light.point(pos, (40.0 * scale ** 2,) * 3))
    elif kind == "area":
        n_dir = tuple(-p for p in pos)
        out.append(Light.area(pos, n_dir, (1.5 * scale, 1.5 * scale), (12.0, 12.0, 12.0)))
    out.append(Light.environment((0.25, 0.27, 0.3)))
    return out


def make_scene(seed: int, *, num_objects: int | None = None, texture_size: int = 256,
               materials: Literal["diffuse", "mixed"] = "diffuse", glossy: bool = False, glass: bool = False,
               lights: Literal["point", "area", "environment", "mixed"] = "mixed",
               unlit: bool = False, ground: bool = True,
               ground_texture: Literal["checker", "noise"] = "checker") -> ProceduralScene:
    """A seeded scene: `num_objects` (default 2-4) shapes on a ground plane, procedural textures.

    glossy / glass turn one object into a rough conductor / rough dielectric; `unlit` gives every mesh
    Material.unlit() (the colour as is, for exact backend comparisons). Same seed, same scene.
    `ground_texture`: "checker" (default) is one fixed 12 x 12 checkerboard, periodic, so the ground alone
    cannot tell two views' azimuths apart beyond a quarter turn and one square; "noise" is aperiodic
    multi-octave noise in two contrasting colours, drawn from a generator of its own (seed +
    GROUND_SEED_OFFSET), so the objects, lights and cameras are those of the checker scene of that seed.
    """
    if num_objects is not None and not 1 <= num_objects <= 12:
        raise DistillError(f"num_objects: expected 1 to 12, got {num_objects}")
    if ground_texture not in ("checker", "noise"):
        raise DistillError(f"ground_texture: {ground_texture!r} is not checker or noise")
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
        gtex = textures.checker(texture_size, 12, (0.8, 0.78, 0.72), (0.35, 0.33, 0.3)) \
            if ground_texture == "checker" else ground_noise(seed, texture_size)
        meshes.append(Mesh(gv, gf, uv=guv, texture=gtex, material=Material.unlit() if unlit else Material.diffuse(),
                           name="ground"))
    light_list = [] if unlit else draw_lights(g, lights)
    return ProceduralScene(Scene(meshes, light_list, background=(0.0, 0.0, 0.0)), center, radius, int(seed), shapes)
