"""Time per frame of GLRenderer and MitsubaRenderer against resolution, mesh size and spp.

Example:
  distill bench render                                   # the full sweep (several minutes on 2 cores)
  distill bench render --sizes 128 --faces 1000 --spp 1 16
"""
from __future__ import annotations

import argparse
import math
import statistics
import time


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--sizes", type=int, nargs="+", default=[128, 256, 512], help="square image sizes")
    p.add_argument("--faces", type=int, nargs="+", default=[1000, 10000, 50000, 200000])
    p.add_argument("--spp", type=int, nargs="+", default=[1, 4, 16, 64, 256])
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--backends", nargs="+", choices=("gl", "mitsuba"), default=["gl", "mitsuba"])


def bench_scene(faces: int):
    """A textured, lit sphere with about `faces` triangles, and a camera framing it."""
    from renderers import Light, Material, Mesh, Scene
    from renderers import primitives as prim

    from ..data.textures import checker

    rings = max(4, round(math.sqrt(faces / 4)))
    v, f, uv = prim.uv_sphere(1.0, rings=rings, segments=2 * rings)
    mesh = Mesh(v, f, uv=uv, texture=checker(256), material=Material.diffuse())
    scene = Scene([mesh], [Light.point((3.0, 3.0, 3.0), (30.0, 30.0, 30.0))])
    return scene, mesh.num_faces


def _time(fn, repeats: int) -> float:
    fn()  # warm-up: context creation, kernel compilation
    ts = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t0)
    return statistics.median(ts)


def run(args: argparse.Namespace) -> int:
    from renderers import Camera, GLRenderer, MitsubaRenderer
    from renderers.mitsuba_backend import backend_info

    rows = []
    print(f"{'backend':<10} {'variant':<14} {'size':>6} {'faces':>8} {'spp':>5} {'ms/frame':>10}")
    for faces in args.faces:
        scene, nf = bench_scene(faces)
        for size in args.sizes:
            cam = Camera.look_at([0.0, -3.2, 1.2], [0.0, 0.0, 0.0], width=size, height=size)
            if "gl" in args.backends:
                gl = GLRenderer()
                t = _time(lambda: gl.render(scene, cam), args.repeats)
                rows.append(("gl", "moderngl", size, nf, "-", t))
                print(f"{'gl':<10} {rows[-1][1]:<14} {size:>6} {nf:>8} {'-':>5} {1000 * t:>10.2f}", flush=True)
            if "mitsuba" in args.backends:
                for spp in args.spp:
                    r = MitsubaRenderer(spp=spp, max_depth=3)
                    t = _time(lambda: r.render(scene, cam), max(1, args.repeats if spp <= 64 else 1))
                    variant = backend_info()["variant"] or "mitsuba"
                    rows.append(("mitsuba", variant, size, nf, spp, t))
                    print(f"{'mitsuba':<10} {variant:<14} {size:>6} {nf:>8} {spp:>5} {1000 * t:>10.2f}", flush=True)
    return 0
