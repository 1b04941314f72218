"""MitsubaRenderer geometry gradients against finite differences on real meshes (mesh x integrator x parameter).

Each row: a loss on the rendered image (linear light, smooth random weights, black background), its gradient
by MitsubaRenderer (dr.wrap) against central differences of the same renderer's primal render (same seed) at
two step sizes, which must agree with each other. Parameters: a rigid translation (3), a rotation about the
mesh's centre (3, axis-angle) and a per-vertex displacement along the normals (3 smooth fields).
rel = |ad - fd| / |fd|; cos = cosine(ad, fd); fd2 = |fd(h) - fd(2h)| / |fd(h)| (agreement of the references).
Meshes: primitives (sphere, torus, blob) and pymeshlab's sample meshes (bunny, cow, bone: welded, lit by two point
lights under both integrators). docs/gradients.md has the measured table and what it shows.

Example:
  distill bench fd                                    # every row (tens of minutes on 2 cores)
  distill bench fd --meshes sphere --params translation --size 24
  distill bench fd --meshes bunny cow bone --params translation [--shadow-edges] [--max-depth 2]
"""
from __future__ import annotations

import argparse
import math
import time
from dataclasses import dataclass

import torch
import torch.nn.functional as F

from distill.errors import DistillError

MESHES = ("sphere", "torus", "blob", "bunny", "cow", "bone")
# Real meshes (pymeshlab's sample scans and models), welded, decimated to REAL_FACES, coloured by a smooth function
# of position (a projected texture: no UV seams) and always lit by the two point lights, under both integrators.
REAL = {"bunny": ("bunny.obj", "y"), "cow": ("cow.obj", "y"), "bone": ("bone.ply", "z")}
REAL_FACES = 1500
INTEGRATORS = ("direct_projective", "prb_projective")
PARAMS = ("translation", "rotation", "displacement")
THRESHOLD = {"geometry": 0.10, "appearance": 0.05, "cosine": 0.99}
# Rows outside the thresholds for a known reason (printed 'known', not counted as failures).
KNOWN = {
    ("sphere", "prb_projective", "rotation"):
        "a lit sphere turning in place: Mitsuba's interior derivative is biased (prb, with no silhouette term, gives "
        "the same AD, 2x the FD on one axis, at 64 and 256 spp; 13 % at 64 spp is chance, another seed gives 118 %); "
        "neither the seams (welded: off alike), the shadow term (sppi=0: alike) nor our vertex normals (constant: "
        "alike); on Mitsuba alone: scripts/mitsuba_repro_lit_gradient.py --case G; --weld-gradient: 5.2 / 3.5 % at "
        "seeds 0 / 1",
    ("torus", "prb_projective", "translation"):
        "UV seams are boundaries to Mitsuba's C++ shadow-silhouette sampling (prb_projective's indirect term): with "
        "vertex colours, the seam torus is 38 % off, a welded copy 9.7 %; on Mitsuba alone: "
        "scripts/mitsuba_repro_lit_gradient.py --case H; --weld-gradient: 10.8 / 22.7 % at seeds 0 / 1",
    ("torus", "prb_projective", "rotation"):
        "as the torus translation (seam torus 43 %, welded copy 12 %: the rest is the turning-in-place bias); on "
        "Mitsuba alone: scripts/mitsuba_repro_lit_gradient.py --case H; --weld-gradient: 8.6 / 8.1 % at seeds 0 / 1",
}
_REAL_KNOWN = ("lit welded real mesh: Mitsuba's AD is biased here (seeds agree, FD steps agree), not a variance "
               "(docs/gradients.md; scripts/mitsuba_repro_lit_gradient.py shows it on Mitsuba alone, 15-25 % per "
               "axis); "
               "point lights' shadow edges are one missing term (--shadow-edges adds it) but not the larger part")
_REAL_ROTATION = ("lit welded real mesh turning in place: biased on Mitsuba alone "
                  "(scripts/mitsuba_repro_lit_gradient.py cases D and E: the bunny 72 % off with the two point "
                  "lights and 39 % with one light at the camera, where its translation is within noise; prb, which "
                  "has no boundary term, gives the same AD as prb_projective, so the projective boundary term adds "
                  "almost nothing while FD differs by 40 %)")
_REAL_DISPLACEMENT = ("lit welded real mesh displaced along its normals: biased on Mitsuba alone "
                      "(scripts/mitsuba_repro_lit_gradient.py case F: the bunny 14 % off with one light at the camera)")
KNOWN.update({(m, i, "translation"): _REAL_KNOWN for m in REAL for i in INTEGRATORS})
KNOWN.update({(m, i, "rotation"): _REAL_ROTATION for m in REAL for i in INTEGRATORS})
KNOWN.update({(m, i, "displacement"): _REAL_DISPLACEMENT for m in REAL for i in INTEGRATORS})


@dataclass(frozen=True)
class Row:
    mesh: str
    integrator: str
    param: str
    rel: float       # |ad - fd| / |fd|
    cos: float       # cosine(ad, fd)
    fd_agree: float  # |fd(h) - fd(2h)| / |fd(h)|
    seconds: float

    @property
    def ok(self) -> bool:
        return (self.rel <= THRESHOLD["geometry"] and self.cos >= THRESHOLD["cosine"]
                and self.fd_agree <= 0.5 * THRESHOLD["geometry"])


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--meshes", nargs="+", choices=MESHES, default=list(MESHES))
    p.add_argument("--integrators", nargs="+", choices=INTEGRATORS, default=list(INTEGRATORS))
    p.add_argument("--params", nargs="+", choices=PARAMS, default=list(PARAMS))
    p.add_argument("--size", type=int, default=32, help="square image size")
    p.add_argument("--spp", type=int, default=64, help="samples per pixel of the gradient render")
    p.add_argument("--fd-spp", type=int, default=1024, help="samples per pixel of the finite-difference renders")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--max-depth", type=int, default=3, help="path depth of prb_projective (2: direct light only)")
    p.add_argument("--shadow-edges", action="store_true",
                   help="add the shadow-edge term of point lights (MitsubaRenderer(shadow_edges=True), experimental)")
    p.add_argument("--weld-gradient", action="store_true",
                   help="the geometry gradient from a welded copy of seamed meshes "
                        "(MitsubaRenderer(weld_gradient=True))")


def mesh_geometry(name: str):
    """(vertices [V, 3], faces [F, 3], uv [V, 2] or None, vertex colours [V, 3] or None) of a test mesh.

    sphere: renderers.primitives.uv_sphere (UV seam and poles: duplicated vertices); torus: primitives.torus
    (two UV seams); blob: a welded icosphere with a smooth radial bump and vertex colours (no seams)."""
    from renderers import primitives as prim
    if name == "sphere":
        v, f, uv = prim.uv_sphere(0.8, rings=12, segments=24)
        return v, f, uv, None
    if name == "torus":
        v, f, uv = prim.torus(0.6, 0.25, rings=24, segments=12)
        rot = torch.tensor([[1.0, 0.0, 0.0], [0.0, 0.8, -0.6], [0.0, 0.6, 0.8]])  # tilted: the hole shows
        return v @ rot.T, f, uv, None
    if name == "blob":
        v, f = prim.icosphere(0.75, subdivisions=2)
        bump = 1.0 + 0.15 * torch.sin(3.0 * v[:, 0]) * torch.cos(2.0 * v[:, 1]) + 0.1 * v[:, 2]
        colours = 0.25 + 0.5 * (v / 0.75 * 0.5 + 0.5)
        return v * bump[:, None], f, None, colours.clamp(0, 1)
    if name in REAL:
        v, f = real_mesh(name)
        colours = 0.25 + 0.5 * (v / float(v.norm(dim=1).max()) * 0.5 + 0.5)
        return v, f, None, colours.clamp(0, 1)
    raise DistillError(f"mesh: unknown {name!r}; use one of {MESHES}")


def real_mesh(name: str, faces: int = REAL_FACES) -> tuple[torch.Tensor, torch.Tensor]:
    """(vertices [V, 3], faces [F, 3]) of one of pymeshlab's sample meshes (REAL): close vertices merged (welded),
    quadric-decimated to `faces`, z up, centred on its bounding box, radius 0.8 (deterministic)."""
    import os

    import numpy as np
    import pymeshlab
    path = os.path.join(os.path.dirname(pymeshlab.__file__), "tests", "sample_meshes", REAL[name][0])
    if not os.path.exists(path):
        raise DistillError(f"mesh: {name!r} needs pymeshlab's sample meshes ({path} is missing); reinstall pymeshlab")
    ms = pymeshlab.MeshSet()
    ms.load_new_mesh(path)
    ms.meshing_merge_close_vertices()
    ms.meshing_remove_unreferenced_vertices()
    if ms.current_mesh().face_number() > faces:
        ms.meshing_decimation_quadric_edge_collapse(targetfacenum=faces, preservenormal=True, preservetopology=True)
    m = ms.current_mesh()
    v = torch.from_numpy(np.ascontiguousarray(m.vertex_matrix(), dtype=np.float64))
    f = torch.from_numpy(np.ascontiguousarray(m.face_matrix(), dtype=np.int64))
    if REAL[name][1] == "y":  # y up -> z up, a proper rotation
        v = torch.stack([v[:, 0], -v[:, 2], v[:, 1]], 1)
    v = v - (v.amax(0) + v.amin(0)) / 2
    return (v * (0.8 / v.norm(dim=1).max())).float(), f


def _texture(n: int = 16) -> torch.Tensor:
    """[n, n, 3] smooth sRGB texture in [0.2, 0.8], periodic in u and v and constant along v = 0 and v = 1, so that
    it is continuous across the UV seams and poles of the sphere and the torus (as a bake is, up to a texel): a
    colour jump at a seam would be an image edge inside the surface, which no projective integrator samples."""
    s = torch.linspace(0.0, 2 * math.pi, n)
    U, V = torch.meshgrid(s, s / 2, indexing="xy")                       # u along columns, v (0..pi) along rows
    pattern = torch.stack([torch.cos(U), torch.sin(2 * U + 1), torch.cos(U - 2)], -1) * torch.sin(V)[..., None] ** 2
    return 0.5 + 0.3 * pattern
def _weights(size: int, seed: int) -> torch.Tensor:
    """[H, W, 3] smooth positive per-pixel weights (a smooth adjoint; see MitsubaRenderer's docstring)."""
    g = torch.Generator().manual_seed(seed)
    small = torch.rand(1, 3, 3, 3, generator=g)
    return 0.5 + F.interpolate(small, size=(size, size), mode="bilinear", align_corners=False)[0].permute(1, 2, 0)


def camera(size: int):
    from renderers import Camera
    K = torch.tensor([[1.1 * size, 0.0, (size - 1) / 2], [0.0, 1.1 * size, (size - 1) / 2], [0.0, 0.0, 1.0]])
    return Camera.look_at([0.4, -3.0, 1.2], [0.0, 0.0, 0.0], K=K, width=size, height=size)


def _rotation(p: torch.Tensor) -> torch.Tensor:
    """[3, 3] rotation exp([p]x) of an axis-angle vector (differentiable)."""
    z = torch.zeros((), dtype=p.dtype)
    skew = torch.stack([torch.stack([z, -p[2], p[1]]), torch.stack([p[2], z, -p[0]]),
                        torch.stack([-p[1], p[0], z])])
    return torch.linalg.matrix_exp(skew)


def deformation(param: str, v0: torch.Tensor, faces: torch.Tensor):
    """(fn(p [3]) -> vertices [V, 3], step h for central differences). Copies of a vertex move together."""
    from renderers import Mesh
    from renderers import primitives as prim
    centre = v0.mean(0)
    extent = float((v0.amax(0) - v0.amin(0)).max())
    if param == "translation":
        return (lambda p: v0 + p), 0.02 * extent
    if param == "rotation":
        return (lambda p: (v0 - centre) @ _rotation(p).T + centre), 0.02
    if param == "displacement":
        index, wf = prim.weld(v0, faces)
        wv = prim.weld_positions(v0, index)
        normals = Mesh(wv, wf).vertex_normals()[index]                   # [V, 3], shared by copies
        x = (v0 - centre) / extent
        fields = torch.stack([torch.sin(3 * x[:, 0] + 1), torch.cos(2 * x[:, 1]) * x[:, 2] * 2,
                              1 + 0 * x[:, 0]], 1)                        # [V, 3] smooth
        return (lambda p: v0 + normals * (fields @ p)[:, None]), 0.02 * extent
    raise DistillError(f"param: unknown {param!r}; use one of {PARAMS}")


def scene_fn(mesh: str, integrator: str, param: str):
    """(fn(p) -> renderers.Scene, h) for one row: unlit for direct_projective, lit (two point lights) else."""
    from renderers import Light, Material, Mesh, Scene
    v0, f, uv, colours = mesh_geometry(mesh)
    deform, h = deformation(param, v0, f)
    texture = _texture() if uv is not None else None
    lit = integrator == "prb_projective" or mesh in REAL
    material = Material.diffuse() if lit else Material.unlit()
    lights = [Light.point((2.0, -3.0, 3.0), (20.0, 20.0, 20.0)), Light.point((-3.0, -1.0, 1.0), (8.0, 8.0, 8.0))]
    return (lambda p: Scene([Mesh(deform(p), f, uv=uv, texture=texture, vertex_colors=colours,
                                  material=material)], lights if lit else [])), h


def loss(renderer, scene, cam, w) -> torch.Tensor:
    """Mean of w * rgb in linear light."""
    from renderers.color import srgb_to_linear
    return (srgb_to_linear(renderer.render(scene, cam).rgb) * w).mean()


def fd_row(mesh: str, integrator: str, param: str, *, size: int = 32, spp: int = 64, fd_spp: int = 1024,
           seed: int = 0, max_depth: int = 3, shadow_edges: bool = False, weld_gradient: bool = False) -> Row:
    """One row of the table: AD gradient of `loss` against central differences at steps h and 2h."""
    from renderers import MitsubaRenderer
    t0 = time.perf_counter()
    make, h = scene_fn(mesh, integrator, param)
    cam, w = camera(size), _weights(size, seed + 1)
    p0 = torch.zeros(3)
    x = p0.clone().requires_grad_()
    ad_r = MitsubaRenderer(spp=spp, max_depth=max_depth, seed=seed, integrator=integrator, shadow_edges=shadow_edges,
                           weld_gradient=weld_gradient)
    loss(ad_r, make(x), cam, w).backward()
    ad = x.grad.double()
    fd_r = MitsubaRenderer(spp=fd_spp, max_depth=max_depth, seed=seed + 7, integrator=integrator)

    def central(step):
        g = torch.zeros(3, dtype=torch.float64)
        with torch.no_grad():
            for k in range(3):
                e = torch.zeros(3)
                e[k] = step
                g[k] = (float(loss(fd_r, make(p0 + e), cam, w)) - float(loss(fd_r, make(p0 - e), cam, w))) / (2 * step)
        return g

    fd, fd2 = central(h), central(2 * h)
    rel = float((ad - fd).norm() / fd.norm().clamp_min(1e-12))
    cos = float(F.cosine_similarity(ad, fd, dim=0))
    agree = float((fd - fd2).norm() / fd.norm().clamp_min(1e-12))
    return Row(mesh, integrator, param, rel, cos, agree, time.perf_counter() - t0)


def format_row(r: Row) -> str:
    verdict = "ok" if r.ok else "known" if (r.mesh, r.integrator, r.param) in KNOWN else "FAIL"
    return (f"{r.mesh:<8} {r.integrator:<18} {r.param:<13} {100 * r.rel:>7.1f}% {r.cos:>8.4f} "
            f"{100 * r.fd_agree:>6.1f}% {r.seconds:>6.1f}  {verdict}")


def run(args: argparse.Namespace) -> int:
    from renderers import _mi_env
    mi, dr = _mi_env.use_variant(None, None)
    options = "".join(f", {k}" for k in ("weld_gradient", "shadow_edges") if getattr(args, k))
    print(f"# {mi.variant()}, Dr.Jit threads {dr.thread_count()}, {args.size}x{args.size}, "
          f"spp {args.spp} (AD, seed {args.seed}) / {args.fd_spp} (FD, seed {args.seed + 7}), "
          f"max_depth {args.max_depth}{options}; thresholds rel <= {THRESHOLD['geometry']:.0%}, "
          f"cos >= {THRESHOLD['cosine']}, FD steps agree within {THRESHOLD['geometry'] / 2:.0%}")
    print(f"{'mesh':<8} {'integrator':<18} {'parameter':<13} {'rel err':>8} {'cosine':>8} {'fd2':>7} {'s':>6}")
    bad, known = 0, []
    for mesh in args.meshes:
        for integ in args.integrators:
            for param in args.params:
                r = fd_row(mesh, integ, param, size=args.size, spp=args.spp, fd_spp=args.fd_spp, seed=args.seed,
                           max_depth=args.max_depth, shadow_edges=args.shadow_edges,
                           weld_gradient=args.weld_gradient)
                if not r.ok and (mesh, integ, param) in KNOWN:
                    known.append((mesh, integ, param))
                else:
                    bad += not r.ok
                print(format_row(r), flush=True)
    for k in known:
        print(f"# known: {' '.join(k)}: {KNOWN[k]}")
    print(f"# {bad} row(s) outside the thresholds" + (f", {len(known)} known" if known else ""))
    return 0
