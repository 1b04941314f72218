"""distill.bake: xatlas in a child process (crash and hang become AtlasError), baking, oracle round trip PSNR."""
import time

import numpy as np
import pytest
import torch

from renderers import GLRenderer, Mesh, Scene
from renderers import primitives

from distill._synthetic import box_over_ground, orbit_cameras
from distill.bake import (AtlasError, AtlasSettings, BakeError, BakeSettings, bake, pull_push,
                          spatial_chunks, uv_atlas)
from distill.geometry import FuseSettings, GeometrySource, fuse_depth

SIZE = 256  # image size of the round trip


def psnr(a, b, mask) -> float:
    return float(-10 * torch.log10(((a - b) ** 2)[mask].mean().clamp_min(1e-12)))


def merged(scene) -> Mesh:
    vs, fs, off = [], [], 0
    for m in scene.meshes:
        vs.append(m.vertices)
        fs.append(m.faces + off)
        off += m.vertices.shape[0]
    return Mesh(torch.cat(vs), torch.cat(fs), name="truth")


@pytest.fixture(scope="module")
def rig():
    scene = box_over_ground(texture_size=256)
    src_cams = orbit_cameras(8, size=SIZE)
    held = orbit_cameras(3, size=SIZE, start_deg=22.5, elevation_deg=45.0)
    gl = GLRenderer()
    return scene, src_cams, held, gl.render(scene, src_cams), gl.render(scene, held)


def test_spatial_chunks_bound_size_and_cover_all_faces():
    v, f, _ = primitives.uv_sphere(rings=40, segments=80)
    chunk = spatial_chunks(v.numpy(), f.numpy(), 1000)
    counts = np.bincount(chunk)
    assert counts.sum() == f.shape[0] and counts.max() <= 1000 and len(counts) >= f.shape[0] // 1000


def test_uv_atlas_gives_uv_in_unit_square_and_keeps_faces():
    v, f, _ = primitives.torus()
    m = uv_atlas(Mesh(v, f, name="torus"), 256, AtlasSettings(chunk_faces=500))
    assert m.num_faces == f.shape[0] and m.uv is not None
    assert m.uv.min() >= 0 and m.uv.max() <= 1
    assert torch.allclose(m.vertices[m.faces].mean(1).sum(0), v[f].mean(1).sum(0), atol=1e-3)


def test_xatlas_crash_becomes_atlas_error(monkeypatch):
    v, f, _ = primitives.box()
    monkeypatch.setenv("DISTILL_XATLAS_FAULT", "crash")
    with pytest.raises(AtlasError, match=r"crate_box.*killed by signal 6.*decimate"):
        uv_atlas(Mesh(v, f, name="crate_box"))


def test_xatlas_hang_becomes_atlas_error_after_timeout(monkeypatch):
    v, f, _ = primitives.box()
    monkeypatch.setenv("DISTILL_XATLAS_FAULT", "hang")
    t0 = time.perf_counter()
    with pytest.raises(AtlasError, match=r"slow_box.*ran past 2 s.*timeout_s"):
        uv_atlas(Mesh(v, f, name="slow_box"), settings=AtlasSettings(timeout_s=2.0))
    assert time.perf_counter() - t0 < 10


def test_pull_push_fills_holes_with_neighbours():
    col = torch.zeros(37, 50, 3)
    w = torch.zeros(37, 50)
    col[:, :25], w[:, :25] = torch.tensor([1.0, 0.0, 0.0]), 1
    col[:, 30:], w[:, 30:] = torch.tensor([0.0, 0.0, 1.0]), 1
    out = pull_push(col, w)
    assert torch.equal(out[w > 0], col[w > 0])
    assert out[:, 25, 0].min() > 0.5 and out[:, 29, 2].min() > 0.5  # holes take their nearest side


def test_bake_inputs_are_checked(rig):
    scene, cams, _, res, _ = rig
    mesh = merged(scene)
    with pytest.raises(BakeError, match="cameras"):
        bake(mesh, res.rgb, cams[:3], size=64)
    with pytest.raises(BakeError, match="size"):
        bake(mesh, res.rgb, cams, size=10)
    far = Mesh(mesh.vertices + torch.tensor([100.0, 0, 0]), mesh.faces, name="elsewhere")
    with pytest.raises(BakeError, match="elsewhere: no texel is visible"):
        bake(far, res.rgb, cams, size=64)


def test_round_trip_on_true_geometry(rig):
    """New atlas on the true surfaces, texture baked from 8 views, rendered at 3 held-out views."""
    scene, cams, held, res, gt = rig
    out = bake(merged(scene), res.rgb, cams, size=512)
    r = GLRenderer().render(Scene(meshes=[out.mesh]), held)
    m = gt.mask & r.mask
    assert m.sum() > 0.99 * gt.mask.sum()
    value = psnr(r.rgb, gt.rgb, m)
    print(f"round trip, true geometry, 512² texture: PSNR {value:.2f} dB on visible pixels at {SIZE}²")
    assert value >= 28.0
    assert out.seen.float().mean() > 0.5 and out.confidence.max() <= 1.0 + 1e-6


def test_round_trip_from_oracle_depth(rig):
    """Depth → fused mesh (Poisson) → xatlas → bake, in VGGT's frame; held-out PSNR vs the true renders."""
    _, cams, held, res, gt = rig
    src = GeometrySource.oracle(res.rgb, cams, res.depth, res.mask)
    mesh = fuse_depth(src.depth, src.cameras, images=src.images,
                      settings=FuseSettings(poisson_depth=7, face_budget=10_000, max_points=60_000))
    out = bake(mesh, src.images, src.cameras, src.confidence, size=1024,
               settings=BakeSettings(atlas=AtlasSettings(face_budget=10_000)))
    assert out.mesh.num_faces <= 10_000
    r = GLRenderer().render(Scene(meshes=[out.mesh]), src.to_canonical(held))
    m = gt.mask & r.mask
    value = psnr(r.rgb, gt.rgb, m)
    print(f"round trip, oracle depth -> fused mesh ({out.mesh.num_faces} faces), 1024² texture: "
          f"PSNR {value:.2f} dB on visible pixels at {SIZE}² (atlas {out.atlas_s:.1f} s, bake {out.bake_s:.1f} s)")
    assert value >= 25.0


def test_refine_texture_with_mitsuba_lowers_the_reprojection_error():
    from distill.bake import refine_texture

    scene = box_over_ground(texture_size=64)
    cams = orbit_cameras(4, size=48)
    res = GLRenderer().render(scene, cams)
    baked = bake(merged(scene), res.rgb, cams, size=128).mesh
    washed = torch.nn.functional.avg_pool2d(baked.texture.permute(2, 0, 1)[None], 9, 1, 4)[0].permute(1, 2, 0)
    start = Mesh(baked.vertices, baked.faces, uv=baked.uv, texture=(0.5 * washed + 0.25).contiguous(),
                 material=baked.material, name="washed")
    out = refine_texture(start, res.rgb, cams, steps=8, lr=0.03)
    print(f"refine: reprojection MSE per step {[round(x, 4) for x in out.losses]}")
    assert out.losses[-1] < 0.3 * out.losses[0]
    assert out.mesh.texture.min() >= 0 and out.mesh.texture.max() <= 1 and not out.mesh.texture.requires_grad
    with pytest.raises(BakeError, match="needs a mesh with uv and a texture"):
        refine_texture(merged(scene), res.rgb, cams)


@pytest.mark.slow
def test_round_trip_on_a_procedural_scene():
    """distill.data's procedural scene (Lambert-lit, view-independent under GL), oracle depth → fused → bake."""
    from distill.data import make_scene

    proc = make_scene(0)
    cams, held = proc.orbit(8, SIZE, SIZE), proc.orbit(3, SIZE, SIZE, start_deg=22.5, elevation_deg=40.0)
    gl = GLRenderer()
    res, gt = gl.render(proc.scene, cams), gl.render(proc.scene, held)
    src = GeometrySource.oracle(res.rgb, cams, res.depth, res.mask)
    mesh = fuse_depth(src.depth, src.cameras, images=src.images,
                      settings=FuseSettings(poisson_depth=7, face_budget=10_000, max_points=60_000))
    out = bake(mesh, src.images, src.cameras, src.confidence, size=512,
               settings=BakeSettings(atlas=AtlasSettings(face_budget=10_000)))
    r = gl.render(Scene(meshes=[out.mesh]), src.to_canonical(held))
    m = gt.mask & r.mask
    assert m.sum() > 0.98 * gt.mask.sum()
    value = psnr(r.rgb, gt.rgb, m)
    print(f"round trip, procedural scene {proc.shapes}, 512² texture: PSNR {value:.2f} dB at {SIZE}²")
    assert value >= 25.0
