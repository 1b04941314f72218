"""MitsubaRenderer: exact AOVs at pixel centres, camera conventions, unlit colour, determinism, gradients."""
import math

import pytest
import torch
import torch.nn.functional as F

from renderers import Camera, Light, Material, Mesh, RenderInputError, Scene
from renderers import primitives as prim
from renderers.mitsuba_backend import MitsubaRenderer, backend_info


# ----------------------------------------------------------------------------- helpers
def _camera(width=48, height=40, f=52.0, cx=None, cy=None, eye=None, target=(0.0, 0.0, 0.0)):
    """Square pixels, principal point off the centre by default; identity pose (OpenCV) unless `eye`."""
    cx = width / 2 - 3.7 if cx is None else cx
    cy = height / 2 + 2.3 if cy is None else cy
    K = torch.tensor([[f, 0.0, cx], [0.0, f, cy], [0.0, 0.0, 1.0]])
    if eye is None:
        return Camera(K, torch.eye(3, 4), width, height)
    return Camera.look_at(eye, target, K=K, width=width, height=height)


def _quad(x0, x1, y0, y1, z, **kw):
    """A z = const quad seen from the origin (facing -z), uv: u along x, v along y (both 0 -> 1)."""
    v = torch.tensor([[x0, y0, z], [x1, y0, z], [x1, y1, z], [x0, y1, z]])
    f = torch.tensor([[0, 2, 1], [0, 3, 2]])
    uv = torch.tensor([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]])
    return v, f, uv


def _psnr(a, b):
    return float(-10 * torch.log10(((a - b) ** 2).mean().clamp_min(1e-12)))


def _bilinear(tex, u, v):
    """GL-style bilinear lookup (texel centres at (k + 0.5) / size, clamp to edge): tex [h, w, 3], u, v [...]."""
    h, w, _ = tex.shape
    x = (u * w - 0.5).clamp(0, w - 1)
    y = (v * h - 0.5).clamp(0, h - 1)
    x0, y0 = x.floor().long().clamp(max=w - 2), y.floor().long().clamp(max=h - 2)
    ax, ay = (x - x0)[..., None], (y - y0)[..., None]
    t = lambda yy, xx: tex[yy, xx]
    return ((1 - ay) * ((1 - ax) * t(y0, x0) + ax * t(y0, x0 + 1))
            + ay * ((1 - ax) * t(y0 + 1, x0) + ax * t(y0 + 1, x0 + 1)))


def _smooth_texture(h, w, seed):
    g = torch.Generator().manual_seed(seed)
    small = torch.rand(1, 3, max(2, h // 6), max(2, w // 6), generator=g)
    return F.interpolate(small, size=(h, w), mode="bilinear", align_corners=False)[0].permute(1, 2, 0).contiguous()


def _weights(h, w, seed=123):
    g = torch.Generator().manual_seed(seed)
    return torch.rand(h, w, 3, generator=g)


def _check_grad(ad, fd, tol, cos_min=None, floor=1e-3):
    """Relative error of the gradient vector with a floor (as Mitsuba's own tests): |ad - fd| / max(|fd|, floor)."""
    ad, fd = ad.reshape(-1).double(), fd.reshape(-1).double()
    rel = float((ad - fd).norm() / fd.norm().clamp_min(floor))
    cos = float(F.cosine_similarity(ad, fd, dim=0))
    assert rel <= tol, f"relative error {rel:.4f} > {tol} (cos {cos:.5f})"
    if cos_min is not None:
        assert cos >= cos_min, f"cosine {cos:.5f} < {cos_min}"
    return rel, cos


# ----------------------------------------------------------------------------- camera conventions
def test_backend_and_variant():
    r = MitsubaRenderer(spp=1)
    r.render(Scene(), _camera(8, 8))
    info = backend_info()
    assert info["variant"] == info["default_variant"] == ("cuda_ad_rgb" if torch.cuda.is_available() else "llvm_ad_rgb")


def test_sensor_rays_are_camera_pixel_rays():
    """OpenCV pixel centre (i, j) is Mitsuba film position (i + 0.5, j + 0.5), principal point off the centre."""
    from renderers import _mi_env, _mi_scene
    mi, _ = _mi_env.use_variant(None, None)
    cam = _camera(40, 30, f=37.0, cx=13.2, cy=19.9, eye=(2.0, -1.0, 1.5))
    sensor = _mi_scene.make_sensor(mi, cam, 0, 1, (1e-3, 1e3))
    H, W = cam.height, cam.width
    jj, ii = torch.meshgrid(torch.arange(H, dtype=torch.float32), torch.arange(W, dtype=torch.float32), indexing="ij")
    pos = mi.Point2f(((ii + 0.5) / W).reshape(-1).numpy(), ((jj + 0.5) / H).reshape(-1).numpy())
    ray, _ = sensor.sample_ray(0.0, 0.5, pos, mi.Point2f(0.5, 0.5))
    import numpy as np
    d = torch.from_numpy(np.array(ray.d)).reshape(3, -1).T.reshape(H, W, 3)
    o = torch.from_numpy(np.array(ray.o)).reshape(3, -1).T
    origin, dirs = cam.pixel_rays()
    assert torch.allclose(o, origin[0].expand_as(o), atol=3e-3)  # Mitsuba starts rays at the near plane
    e = dirs[0].double()
    angle = torch.atan2(torch.linalg.cross(d.double(), e).norm(dim=-1), (d.double() * e).sum(-1))
    assert angle.max() < 1e-6, f"max angle between Mitsuba and Camera pixel rays {angle.max():.2e} rad"


@pytest.mark.parametrize("material", [Material.unlit((1.0, 1.0, 1.0)), Material.emitter((1.0, 1.0, 1.0))])
def test_small_object_lands_on_projected_pixel(material):
    """A quad 0.6 px wide around a point that Camera.project sends to pixel (i, j): mask and rgb there only.

    unlit point-samples the pixel centre (full colour); the emitter is path traced with a box filter
    (the pixel shows the 0.36 of its area that the quad covers)."""
    cam = _camera(48, 40, cx=17.3, cy=24.6)
    i, j, z = 31, 9, 4.0
    K = cam.K[0]
    p = torch.tensor([(i - K[0, 2]) / K[0, 0] * z, (j - K[1, 2]) / K[1, 1] * z, z])
    uvp, _ = cam.project(p[None])
    assert torch.allclose(uvp[0, 0], torch.tensor([float(i), float(j)]), atol=1e-4)
    half = 0.3 * z / float(K[0, 0])
    v, f, _ = _quad(p[0] - half, p[0] + half, p[1] - half, p[1] + half, z)
    res = MitsubaRenderer(spp=64).render(Scene([Mesh(v, f, material=material)]), cam)
    assert res.mask[j, i] and res.mask.sum() == 1
    lum = res.rgb[..., 0]
    assert lum.argmax() == j * cam.width + i
    lum2 = lum.clone()
    lum2[j, i] = 0
    assert lum2.max() == 0, "the quad's light spilled into a neighbouring pixel"
    if material.kind == "unlit":
        assert abs(float(lum[j, i]) - 1.0) < 1e-6
    else:
        assert 0.55 < lum[j, i] < 0.72  # sRGB(0.36) = 0.63


def test_rejects_non_square_pixels():
    K = torch.tensor([[50.0, 0.0, 16.0], [0.0, 45.0, 16.0], [0.0, 0.0, 1.0]])
    with pytest.raises(RenderInputError, match="square pixels"):
        MitsubaRenderer(spp=1).render(Scene(), Camera(K, torch.eye(3, 4), 32, 32))


# ----------------------------------------------------------------------------- AOVs
def test_depth_of_tilted_plane_is_analytic():
    cam = _camera(48, 40)
    # plane through (0, 0, 3) with normal n; quad large enough to fill the view
    n = torch.tensor([0.3, -0.2, -1.0])
    n = n / n.norm()
    c = torch.tensor([0.0, 0.0, 3.0])
    a = torch.linalg.cross(n, torch.tensor([0.0, 1.0, 0.0]))
    a = a / a.norm()
    b = torch.linalg.cross(n, a)
    s = 10.0
    v = torch.stack([c - s * a - s * b, c + s * a - s * b, c + s * a + s * b, c - s * a + s * b])
    f = torch.tensor([[0, 1, 2], [0, 2, 3]])
    res = MitsubaRenderer(spp=1).render(Scene([Mesh(v, f)]), cam)
    _, dirs = cam.pixel_rays()
    d = dirs[0].double()
    t = (c.double() @ n.double()) / (d @ n.double())
    z = t * d[..., 2]
    assert res.mask.all()
    rel = ((res.depth.double() - z).abs() / z).max()
    assert rel < 1e-5, f"plane z-depth rel err {rel:.2e}"
    # n points toward the camera: the normal is n for either winding of the faces
    for faces in (f, f.flip(1)):
        nn = MitsubaRenderer(spp=1).render(Scene([Mesh(v, faces)]), cam).normal.reshape(-1, 3)
        assert torch.allclose(nn, n.expand_as(nn), atol=1e-5)


def test_sphere_depth_mask_normal():
    cam = _camera(48, 48, f=60.0, eye=(0.0, -4.0, 0.5))
    r = 1.0
    v, f, _ = prim.uv_sphere(r, rings=64, segments=128)
    res = MitsubaRenderer(spp=1).render(Scene([Mesh(v, f)]), cam)
    o, dirs = cam.pixel_rays()
    o, d = o[0].double(), dirs[0].double()
    b = (d * o).sum(-1)
    disc = b ** 2 - (o @ o - r * r)
    t = -b - disc.clamp_min(0).sqrt()
    fwd = cam.cam_from_world[0, 2, :3].double()
    z = t * (d @ fwd)
    sag = r * (1 - math.cos(math.pi / 64))  # tessellation error bound
    safe = disc > 0.05  # away from the silhouette
    assert (res.mask[safe]).all() and not res.mask[disc < -0.05].any()
    err = (res.depth.double() - z).abs()[safe]
    assert err.max() < 2 * sag, f"sphere depth err {err.max():.2e}"
    p = o + t[..., None] * d
    cos = (res.normal.double() * p / r).sum(-1)[safe]
    assert cos.min() > 0.999
    assert (res.depth[~res.mask] == 0).all() and (res.normal[~res.mask] == 0).all()
    assert res.depth.dtype == torch.float32 and res.mask.dtype == torch.bool


def test_area_light_is_not_in_the_aovs_and_environment_replaces_background():
    cam = _camera(32, 32)
    v, f, _ = _quad(-0.3, 0.3, -0.3, 0.3, 3.0)
    light = Light.area((0.0, 0.0, 2.0), normal=(0.0, 0.0, 1.0), size=(0.2, 0.2))
    res = MitsubaRenderer(spp=4).render(Scene([Mesh(v, f)], [light], background=(0.2, 0.2, 0.2)), cam)
    quad_only = MitsubaRenderer(spp=4).render(Scene([Mesh(v, f)]), cam)
    assert torch.equal(res.mask, quad_only.mask) and torch.equal(res.depth, quad_only.depth)
    env = MitsubaRenderer(spp=4).render(Scene([], [Light.environment((0.5, 0.5, 0.5))], background=(1, 0, 0)), cam)
    assert torch.allclose(env.rgb, torch.tensor(0.7354), atol=1e-3)  # sRGB(0.5), not the red background


def test_empty_scene_and_mesh_without_faces():
    cam = _camera(16, 12)
    empty = Mesh(torch.zeros(3, 3), torch.zeros(0, 3, dtype=torch.int64))
    for scene in (Scene(background=(0.2, 0.4, 0.6)), Scene([empty], background=(0.2, 0.4, 0.6))):
        res = MitsubaRenderer(spp=2).render(scene, cam)
        assert res.rgb.shape == (12, 16, 3) and res.depth.shape == (12, 16)
        assert res.mask.shape == (12, 16) and res.normal.shape == (12, 16, 3)
        assert not res.mask.any() and (res.depth == 0).all() and (res.normal == 0).all()
        assert torch.allclose(res.rgb, torch.tensor([0.2, 0.4, 0.6]).expand(12, 16, 3), atol=1e-5)


def test_batched_cameras_add_a_leading_axis():
    cams = Camera.orbit(2, 3.0, width=24, height=20)
    v, f, _ = prim.box()
    scene = Scene([Mesh(v, f)], [Light.directional((0.0, 0.0, -1.0))])
    res = MitsubaRenderer(spp=2).render(scene, cams)
    assert res.rgb.shape == (2, 20, 24, 3) and res.depth.shape == (2, 20, 24) and res.mask.shape == (2, 20, 24)
    one = MitsubaRenderer(spp=2).render(scene, cams[1])
    assert torch.equal(one.depth, res.depth[1]) and torch.equal(one.mask, res.mask[1])


# ----------------------------------------------------------------------------- colour
def test_unlit_texture_matches_bilinear_lookup():
    """Unlit shows the sRGB texture as is: compare with a bilinear lookup at each pixel centre's uv."""
    cam = _camera(48, 40)
    x0, x1, y0, y1, z = -1.2, 1.0, -0.9, 0.8, 3.0
    v, f, uv = _quad(x0, x1, y0, y1, z)
    tex = _smooth_texture(24, 32, seed=1)
    res = MitsubaRenderer(spp=128).render(Scene([Mesh(v, f, uv=uv, texture=tex, material=Material.unlit())],
                                                background=(0.0, 1.0, 0.0)), cam)
    K = cam.K[0]
    jj, ii = torch.meshgrid(torch.arange(40.0), torch.arange(48.0), indexing="ij")
    x = (ii - K[0, 2]) / K[0, 0] * z
    y = (jj - K[1, 2]) / K[1, 1] * z
    u, vv = (x - x0) / (x1 - x0), (y - y0) / (y1 - y0)
    inside = (u > 0) & (u < 1) & (vv > 0) & (vv < 1)
    assert torch.equal(res.mask, inside)
    ref = _bilinear(tex, u, vv)
    ref = torch.where(inside[..., None], ref, torch.tensor([0.0, 1.0, 0.0]))
    px = 1.0 / (x1 - x0) * z / K[0, 0]  # one pixel in u
    interior = (u > px) & (u < 1 - px) & (vv > px) & (vv < 1 - px)
    p = _psnr(res.rgb[interior], ref[interior])
    print(f"unlit texture vs bilinear lookup: PSNR {p:.1f} dB")
    assert p >= 35.0, f"unlit PSNR {p:.2f} dB"
    # background shown where nothing is hit (away from the quad's edges)
    far = ~F.max_pool2d(inside.float()[None, None], 3, 1, 1)[0, 0].bool()
    assert torch.allclose(res.rgb[far], torch.tensor([0.0, 1.0, 0.0]), atol=1e-6)


def test_unlit_vertex_colors_and_constant():
    cam = _camera(32, 32)
    v, f, _ = _quad(-2.0, 2.0, -2.0, 2.0, 3.0)
    col = torch.tensor([[0.2, 0.4, 0.6]]).expand(4, 3)
    res = MitsubaRenderer(spp=4).render(Scene([Mesh(v, f, vertex_colors=col, material=Material.unlit())]), cam)
    assert torch.allclose(res.rgb, col[0].expand(32, 32, 3), atol=2e-6)
    for faces in (f, f.flip(1)):  # unlit is seen from both sides
        res = MitsubaRenderer(spp=4).render(Scene([Mesh(v, faces, material=Material.unlit((0.9, 0.1, 0.5)))]), cam)
        assert torch.allclose(res.rgb, torch.tensor([0.9, 0.1, 0.5]).expand(32, 32, 3), atol=2e-6)


def test_materials_and_lights_render():
    cam = _camera(32, 32, eye=(2.5, -2.5, 2.0))
    bv, bf, buv = prim.box((0.8, 0.8, 0.8), (0.0, 0.0, 0.4))
    gv, gf, _ = prim.grid_plane((4.0, 4.0))
    sv, sf, _ = prim.uv_sphere(0.3, (0.8, -0.6, 0.3), rings=12, segments=24)
    lights = [Light.point((2.0, -1.0, 3.0), (20.0, 20.0, 20.0)), Light.directional((0.3, 0.2, -1.0)),
              Light.area((0.0, 0.0, 2.5), size=(0.5, 0.5)), Light.environment((0.1, 0.1, 0.1))]
    tex = _smooth_texture(8, 8, seed=5).requires_grad_()  # a texture that a glass box ignores
    for mat in (Material.rough_conductor(0.2, "Au"), Material.rough_dielectric(0.1), Material.emitter((1, 0.5, 0.2), 2.0)):
        box = Mesh(bv, bf, uv=buv, texture=tex, material=mat)
        scene = Scene([box, Mesh(gv, gf), Mesh(sv, sf, material=Material.diffuse((0.2, 0.8, 0.2)))], lights)
        res = MitsubaRenderer(spp=4, max_depth=3).render(scene, cam)
        assert torch.isfinite(res.rgb).all() and 0 <= res.rgb.min() and res.rgb.max() <= 1
        assert res.rgb.mean() > 0.02


# ----------------------------------------------------------------------------- determinism, planning
def _lit_scene(texture=None, vertex_colors=None, n=1):
    gv, gf = prim.grid_plane((2.4, 2.0), n=n)[:2]
    uv = prim.grid_plane((2.4, 2.0), n=n)[2]
    gv = gv[:, [0, 1, 2]] * torch.tensor([1.0, 1.0, 0.0]) + torch.tensor([0.0, 0.0, 3.0])
    mesh = Mesh(gv, gf, uv=uv, texture=texture, vertex_colors=vertex_colors, material=Material.diffuse())
    return Scene([mesh], [Light.point((0.5, -0.8, 0.5), (6.0, 6.0, 6.0))])


def test_threads_1_is_bit_exact():
    tex = _smooth_texture(8, 8, seed=3)
    scene = _lit_scene(texture=tex)
    cam = _camera(32, 32)
    import drjit as dr
    before = dr.thread_count()
    try:
        a = MitsubaRenderer(spp=8, threads=1, seed=5).render(scene, cam)
        assert dr.thread_count() == 1
        b = MitsubaRenderer(spp=8, threads=1, seed=5).render(scene, cam)
        c = MitsubaRenderer(spp=8, threads=1, seed=6).render(scene, cam)
    finally:
        dr.set_thread_count(before)  # a process-wide setting
    assert torch.equal(a.rgb, b.rgb) and torch.equal(a.depth, b.depth)
    assert not torch.equal(a.rgb, c.rgb)


def test_integrator_choice():
    v, f, uv = prim.box()
    r = MitsubaRenderer()
    assert r.integrator_for(Scene([Mesh(v, f)])) == "prb"
    assert r.integrator_for(Scene([Mesh(v, f, material=Material.unlit())])) == "unlit"
    assert r.integrator_for(Scene([Mesh(v.clone().requires_grad_(), f)])) == "prb_projective"
    assert r.integrator_for(Scene([Mesh(v.clone().requires_grad_(), f, material=Material.unlit())])) == "direct_projective"
    assert MitsubaRenderer(integrator="path").integrator_for(Scene([Mesh(v, f)])) == "path"
    with pytest.raises(RenderInputError):
        MitsubaRenderer(integrator="prb_reparam")


# ----------------------------------------------------------------------------- gradients vs finite differences
def _loss(renderer, scene_fn, param, cam, weights):
    return float((renderer.render(scene_fn(param), cam).rgb * weights).sum())


def _fd(renderer, scene_fn, param, cam, weights, h):
    g = torch.zeros(param.numel())
    flat = param.detach().reshape(-1)
    for k in range(flat.numel()):
        p, m = flat.clone(), flat.clone()
        p[k] += h
        m[k] -= h
        g[k] = (_loss(renderer, scene_fn, p.reshape(param.shape), cam, weights)
                - _loss(renderer, scene_fn, m.reshape(param.shape), cam, weights)) / (2 * h)
    return g


def _ad(renderer, scene_fn, param, cam, weights):
    x = param.detach().clone().requires_grad_(True)
    rgb = renderer.render(scene_fn(x), cam).rgb
    assert rgb.requires_grad
    (rgb * weights).sum().backward()
    return x.grad


def test_texture_gradient_prb_matches_finite_differences():
    cam = _camera(32, 32, f=34.0)
    tex = _smooth_texture(4, 4, seed=7) * 0.6 + 0.2
    scene_fn = lambda t: _lit_scene(texture=t)
    r = MitsubaRenderer(spp=32, max_depth=2, seed=3)
    assert r.integrator_for(scene_fn(tex.requires_grad_())) == "prb"
    w = _weights(32, 32)
    ad = _ad(r, scene_fn, tex, cam, w)
    fd = _fd(r, scene_fn, tex, cam, w, h=1e-2)
    rel, cos = _check_grad(ad, fd, 0.05, 0.99)
    print(f"texture gradient: rel err {rel:.4f}, cosine {cos:.5f}")


def test_vertex_color_gradient_prb_matches_finite_differences():
    cam = _camera(32, 32, f=34.0)
    g = torch.Generator().manual_seed(2)
    col = torch.rand(9, 3, generator=g) * 0.6 + 0.2
    scene_fn = lambda c: _lit_scene(vertex_colors=c, n=2)
    r = MitsubaRenderer(spp=32, max_depth=2, seed=3)
    w = _weights(32, 32, seed=9)
    ad = _ad(r, scene_fn, col, cam, w)
    fd = _fd(r, scene_fn, col, cam, w, h=1e-2)
    rel, cos = _check_grad(ad, fd, 0.05, 0.99)
    print(f"vertex colour gradient: rel err {rel:.4f}, cosine {cos:.5f}")


def test_vertex_translation_gradient_projective_matches_finite_differences():
    """Translate an unlit quad in x and y in front of an environment light: the rgb change is all silhouette.

    The quad's edges sit on pixel centres and the FD step is 0.15 px, so no edge crosses a pixel boundary
    (the loss has kinks there, through the per-pixel weights and the sRGB curve of partial coverage)."""
    cam = _camera(32, 32, f=34.0)
    K, z = cam.K[0], 3.0
    wx = lambda i: float((i - K[0, 2]) / K[0, 0] * z)
    wy = lambda j: float((j - K[1, 2]) / K[1, 1] * z)
    v0, f, _ = _quad(wx(6), wx(23), wy(8), wy(26), z)
    ramp = torch.linspace(0.0, 1.0, 32)
    w = 0.5 * _smooth_texture(32, 32, seed=4) + (ramp[None, :, None] + ramp[:, None, None])  # [32, 32, 3]
    env = Light.environment((0.05, 0.05, 0.05))
    scene_fn = lambda t: Scene([Mesh(v0 + torch.cat([t, torch.zeros(1)]), f, material=Material.unlit((0.9, 0.8, 0.7)))],
                               [env])
    r = MitsubaRenderer(spp=256, seed=1)
    t0 = torch.zeros(2)
    assert r.integrator_for(scene_fn(t0.clone().requires_grad_())) == "direct_projective"
    ad = _ad(r, scene_fn, t0, cam, w)
    fd = _fd(MitsubaRenderer(spp=2048, seed=1, integrator="direct_projective"), scene_fn, t0, cam, w,
             h=0.15 * z / float(K[0, 0]))  # the function AD differentiates (auto would point-sample)
    rel, cos = _check_grad(ad, fd, 0.10)
    print(f"translation gradient: ad {ad.tolist()}, fd {fd.tolist()}, rel err {rel:.4f}, cosine {cos:.5f}")


def test_vertex_translation_gradient_prb_projective_lit_matches_finite_differences():
    """The same translation for a diffuse quad lit by a point light (shading and silhouettes both change)."""
    cam = _camera(32, 32, f=34.0)
    K, z = cam.K[0], 3.0
    wx = lambda i: float((i - K[0, 2]) / K[0, 0] * z)
    wy = lambda j: float((j - K[1, 2]) / K[1, 1] * z)
    v0, f, _ = _quad(wx(6), wx(23), wy(8), wy(26), z)
    ramp = torch.linspace(0.0, 1.0, 32)
    w = 0.5 * _smooth_texture(32, 32, seed=4) + (ramp[None, :, None] + ramp[:, None, None])
    lights = [Light.environment((0.05, 0.05, 0.05)), Light.point((0.0, 0.0, 0.0), (8.0, 8.0, 8.0))]
    scene_fn = lambda t: Scene([Mesh(v0 + torch.cat([t, torch.zeros(1)]), f, material=Material.diffuse((0.9, 0.8, 0.7)))],
                               lights)
    r = MitsubaRenderer(spp=1024, seed=1, max_depth=2)
    t0 = torch.zeros(2)
    assert r.integrator_for(scene_fn(t0.clone().requires_grad_())) == "prb_projective"
    ad = _ad(r, scene_fn, t0, cam, w)
    fd = _fd(MitsubaRenderer(spp=2048, seed=1, max_depth=2, integrator="prb_projective"), scene_fn, t0, cam, w,
             h=0.15 * z / float(K[0, 0]))
    rel, cos = _check_grad(ad, fd, 0.10)
    print(f"lit translation gradient: ad {ad.tolist()}, fd {fd.tolist()}, rel err {rel:.4f}, cosine {cos:.5f}")


# ----------------------------------------------------------------------------- scene kept across calls
def test_scene_is_kept_and_updated_in_place():
    """A second render of the same scene reuses the built Mitsuba scene, a changed texel (in place) updates it in
    place, another camera gets its own AOVs; a moved vertex (in place, or through numpy) builds it anew. Each
    render changes and equals a fresh renderer's."""
    cam = _camera(32, 32)
    v, f, uv = prim.uv_sphere(0.8, (0.0, 0.0, 3.0), rings=8, segments=16)
    tex = _smooth_texture(8, 8, seed=2)
    scene = Scene([Mesh(v, f, uv=uv, texture=tex)], [Light.point((0.5, -1.0, 0.0), (6.0, 6.0, 6.0))])
    r = MitsubaRenderer(spp=4, seed=2)
    a = r.render(scene, cam)
    built = r._built
    v[:, 0] += 0.2                      # every vertex moves
    b = r.render(scene, cam)
    built = r._built
    assert r.render(scene, cam).rgb.equal(b.rgb) and r._built is built, "rebuilt although nothing changed"
    assert not torch.equal(a.rgb, b.rgb) and not torch.equal(a.mask, b.mask)
    fresh = MitsubaRenderer(spp=4, seed=2).render(scene, cam)
    assert torch.equal(b.rgb, fresh.rgb) and torch.equal(b.depth, fresh.depth)
    tex[:, :] = torch.tensor([0.9, 0.1, 0.1])  # every texel
    c = r.render(scene, cam)
    assert r._built is built and not torch.equal(b.rgb, c.rgb)
    assert torch.equal(c.rgb, MitsubaRenderer(spp=4, seed=2).render(scene, cam).rgb)
    cam2 = Camera(cam.K, cam.cam_from_world.clone(), cam.width, cam.height)
    cam2.cam_from_world[0, 0, 3] += 0.1  # the views kept with the scene (AOVs, sensors) are per camera
    e = r.render(scene, cam2)
    assert r._built is built and not torch.equal(c.depth, e.depth)
    assert torch.equal(e.depth, MitsubaRenderer(spp=4, seed=2).render(scene, cam2).depth)
    v.numpy()[:, 1] += 0.1               # a write no version counter sees: compared by value
    g = r.render(scene, cam)
    assert r._built is not built and not torch.equal(c.mask, g.mask)
    assert torch.equal(g.rgb, MitsubaRenderer(spp=4, seed=2).render(scene, cam).rgb)
    built = r._built
    other = Scene([Mesh(v, f[:-4], uv=uv, texture=tex)], scene.lights)  # new faces: built anew
    d = r.render(other, cam)
    assert r._built is not built
    assert torch.equal(d.rgb, MitsubaRenderer(spp=4, seed=2).render(other, cam).rgb)


def test_gradients_after_a_kept_scene_are_fresh():
    """A texture gradient through a kept scene (after a plain render, then after a change) equals a fresh one."""
    cam = _camera(16, 16, f=18.0)
    scene_fn = lambda t: _lit_scene(texture=t)
    w = _weights(16, 16, seed=5)
    kept = MitsubaRenderer(spp=8, seed=3)
    kept.render(scene_fn(_smooth_texture(4, 4, seed=1)), cam)
    g = [_ad(r, scene_fn, _smooth_texture(4, 4, seed=7), cam, w) for r in (kept, MitsubaRenderer(spp=8, seed=3))]
    assert torch.allclose(g[0], g[1], rtol=1e-5, atol=1e-7)


def test_far_scene_is_not_clipped():
    """A quad 2e8 units away (beyond the old fixed far clip of 1e7) renders and hits, as in GL."""
    cam = _camera(16, 16)
    s = 1e8
    v, f, _ = _quad(-2 * s, 2 * s, -2 * s, 2 * s, 2 * s)
    res = MitsubaRenderer(spp=4).render(Scene([Mesh(v, f, material=Material.unlit((0.6, 0.6, 0.6)))]), cam)
    assert res.mask.all() and torch.allclose(res.rgb, torch.tensor(0.6), atol=1e-5)
    assert torch.allclose(res.depth, torch.tensor(2 * s), rtol=1e-5)
