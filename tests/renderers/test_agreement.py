"""GL, Mitsuba and the pure-torch reference agree on the same scene and camera (issue 2, section 3)."""
import pytest
import torch
import torch.nn.functional as F

from distill.data.textures import checker, noise
from renderers import Camera, GLRenderer, Light, Material, Mesh, MitsubaRenderer, Scene
from renderers import primitives as prim
from renderers.reference import rasterize


def _psnr(a, b):
    return float(-10 * torch.log10(((a - b) ** 2).mean().clamp_min(1e-12)))


def _band(mask: torch.Tensor, depth: torch.Tensor) -> torch.Tensor:
    """[H, W] True within one pixel of a silhouette or of a depth discontinuity (> 15 % jump)."""
    m = mask.float()[None, None]
    edge = (F.max_pool2d(m, 3, 1, 1) != -F.max_pool2d(-m, 3, 1, 1))[0, 0]
    d = depth[None, None]
    dmax, dmin = F.max_pool2d(d, 3, 1, 1)[0, 0], -F.max_pool2d(-d, 3, 1, 1)[0, 0]
    jump = (dmax - dmin) > 0.15 * depth.clamp_min(1e-6)
    return edge | jump


def _unlit_scene():
    g = torch.Generator().manual_seed(0)
    v, f, uv = prim.uv_sphere(0.6, (0.0, 0.0, 0.6), rings=24, segments=48)
    sphere = Mesh(v, f, uv=uv, texture=noise(128, g, octaves=2), material=Material.unlit())
    v, f, uv = prim.box((0.6, 0.5, 0.8), (0.9, 0.7, 0.4))
    box = Mesh(v, f, uv=uv, texture=checker(64, 4), material=Material.unlit())
    v, f, uv = prim.grid_plane((4.0, 4.0), n=2)
    colors = torch.rand(v.shape[0], 3, generator=g)
    ground = Mesh(v, f, vertex_colors=colors, material=Material.unlit())
    return Scene([sphere, box, ground], background=(0.1, 0.2, 0.3)), [sphere, box, ground]


def _camera(width=72, height=56):
    # principal point off the centre, square pixels (Mitsuba needs fx == fy)
    K = torch.tensor([[70.0, 0.0, 31.3], [0.0, 70.0, 30.8], [0.0, 0.0, 1.0]])
    return Camera.look_at([2.6, -2.2, 1.9], [0.2, 0.1, 0.4], K=K, width=width, height=height)


@pytest.fixture(scope="module")
def renders():
    scene, meshes = _unlit_scene()
    cam = _camera()
    gl = GLRenderer().render(scene, cam)
    mi = MitsubaRenderer(spp=256, seed=1).render(scene, cam)
    verts, faces, off = [], [], 0
    for m in meshes:
        verts.append(m.vertices)
        faces.append(m.faces + off)
        off += m.vertices.shape[0]
    ref = rasterize(torch.cat(verts), torch.cat(faces), cam)
    return gl, mi, {k: v[0] for k, v in ref.items()}, cam


def test_depth_and_mask_agree(renders):
    gl, mi, ref, _ = renders
    for name, other in (("mitsuba", mi), ("reference", ref)):
        o_mask, o_depth = other.mask if name == "mitsuba" else other["mask"], \
            other.depth if name == "mitsuba" else other["depth"]
        iou = (gl.mask & o_mask).sum() / (gl.mask | o_mask).sum()
        assert iou >= 0.99, f"GL vs {name}: mask IoU {iou:.4f}"
        inside = gl.mask & o_mask & ~_band(gl.mask, gl.depth)
        rel = ((gl.depth - o_depth).abs() / o_depth.clamp_min(1e-6))[inside]
        assert inside.sum() > 1000
        assert rel.max() <= 1e-4, f"GL vs {name}: z-depth rel err {rel.max():.2e}"
        assert (gl.depth[~gl.mask] == 0).all() and (o_depth[~o_mask] == 0).all()


def test_unlit_rgb_agrees(renders):
    """Pixel-centre unlit (Mitsuba's 'unlit' integrator) equals GL; box-filtered path tracing at 256 spp matches
    GL with a 5 x 5 box filter (supersample=5) to >= 35 dB."""
    gl, mi, _, cam = renders
    p = _psnr(gl.rgb, mi.rgb)
    assert p >= 35.0, f"unlit GL vs Mitsuba PSNR {p:.2f} dB"
    scene, _ = _unlit_scene()
    box = MitsubaRenderer(spp=256, seed=2, integrator="path").render(scene, cam)
    gl5 = GLRenderer(supersample=5).render(scene, cam)
    p = _psnr(gl5.rgb, box.rgb)
    assert p >= 35.0, f"unlit GL (5x5 box) vs Mitsuba path (box filter, 256 spp) PSNR {p:.2f} dB"


def test_normals_agree(renders):
    gl, mi, _, _ = renders
    inside = gl.mask & mi.mask & ~_band(gl.mask, gl.depth)
    cos = (gl.normal * mi.normal).sum(-1)[inside]
    assert cos.median() > 0.999 and cos.min() > 0.95


def test_gl_and_mitsuba_pixel_is_the_same_ray():
    """A small sphere centred on a chosen 3-D point lands on the pixel Camera.project gives, in both backends."""
    cam = _camera(64, 48)
    target_px = torch.tensor([45.0, 12.0])
    K, R, t = cam.K[0], cam.cam_from_world[0, :, :3], cam.cam_from_world[0, :, 3]
    ray_cam = torch.linalg.inv(K) @ torch.tensor([target_px[0], target_px[1], 1.0])
    center = R.T @ (ray_cam * 3.0 - t)  # 3 units deep along that pixel's ray
    v, f, _ = prim.uv_sphere(0.02, center.tolist(), rings=12, segments=24)
    scene = Scene([Mesh(v, f, material=Material.unlit((1.0, 1.0, 1.0)))])
    uv, _ = cam.project(center[None])
    assert torch.allclose(uv[0, 0], target_px, atol=1e-3)
    for r in (GLRenderer(), MitsubaRenderer(spp=16)):
        res = r.render(scene, cam)
        ys, xs = torch.nonzero(res.mask, as_tuple=True)
        assert len(xs) >= 1, type(r).__name__
        w = res.rgb[..., 0]
        cy, cx = (w * torch.arange(48.0)[:, None]).sum() / w.sum(), (w * torch.arange(64.0)[None]).sum() / w.sum()
        assert abs(cx - 45.0) < 0.25 and abs(cy - 12.0) < 0.25, f"{type(r).__name__}: centroid ({cx:.2f}, {cy:.2f})"


def test_gl_lambert_matches_mitsuba_direct():
    v, f, uv = prim.uv_sphere(0.8, (0.0, 0.0, 0.0), rings=48, segments=96)
    mesh = Mesh(v, f, uv=uv, texture=checker(64, 6, (0.8, 0.6, 0.4), (0.3, 0.5, 0.7)), material=Material.diffuse())
    scene = Scene([mesh], [Light.point((2.0, -2.5, 2.0), (25.0, 25.0, 25.0))])
    cam = Camera.look_at([0.0, -3.0, 0.8], [0.0, 0.0, 0.0], fov_x_deg=45, width=64, height=64)
    gl = GLRenderer().render(scene, cam)
    mi = MitsubaRenderer(spp=128, integrator="direct").render(scene, cam)
    p = _psnr(gl.rgb, mi.rgb)
    assert p >= 30.0, f"Lambert GL vs Mitsuba direct PSNR {p:.2f} dB"


def test_near_plane_hits_agree():
    """A quad tilted away from z = 1e-4 (below the image centre), in front of a box 3 units away: GL clips it at
    its near plane (max(0.99 z_min, 1e-4 z_far) = 3.5e-4, the upper two thirds of the quad's rows); Mitsuba's
    mask, depth and colour clip at the same plane (its hit mask covered all of the quad before)."""
    cam = Camera(torch.tensor([[40.0, 0.0, 23.5], [0.0, 40.0, 23.5], [0.0, 0.0, 1.0]]), torch.eye(3, 4), 48, 48)
    near = torch.tensor([[-10.0, 0.0, 1e-4], [10.0, 0.0, 1e-4], [10.0, 1.0, 2.5001], [-10.0, 1.0, 2.5001]])
    quad = Mesh(near, torch.tensor([[0, 2, 1], [0, 3, 2]]), material=Material.unlit((0.9, 0.3, 0.2)))
    v, f, _ = prim.box((1.0, 1.0, 1.0), (0.0, 0.0, 3.0))
    scene = Scene([quad, Mesh(v, f, material=Material.unlit((0.2, 0.8, 0.3)))])
    gl = GLRenderer().render(scene, cam)
    mi = MitsubaRenderer(spp=1).render(scene, cam)
    assert 0.05 < gl.mask.float().mean() < 0.95, "the case must clip part of the quad"
    iou = (gl.mask & mi.mask).sum() / (gl.mask | mi.mask).sum()
    assert iou >= 0.98, f"GL vs Mitsuba hit mask IoU {iou:.4f} near the near plane"
    both = gl.mask & mi.mask
    assert ((gl.depth - mi.depth).abs() / gl.depth.clamp_min(1e-6))[both].median() < 1e-3
    p = _psnr(gl.rgb, mi.rgb)
    assert p >= 25.0, f"unlit GL vs Mitsuba near the near plane: PSNR {p:.2f} dB"
