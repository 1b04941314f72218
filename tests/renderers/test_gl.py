"""GLRenderer against the reference rasteriser and analytic answers; conventions, batching, leaks, errors."""
import math

import pytest
import torch

from renderers import Camera, GLRenderer, Light, Material, Mesh, RenderInputError, Scene
from renderers import primitives as P
from renderers.color import linear_to_srgb, srgb_to_linear
from renderers.gl import count_live_gl_objects, projection_matrix
from renderers.reference import rasterize, shade_unlit


def _interior(mask: torch.Tensor, depth: torch.Tensor) -> torch.Tensor:
    """Pixels of `mask` [H, W] whose 4-neighbours are in the mask and at a similar depth (no silhouette band)."""
    m = torch.nn.functional.pad(mask, (1, 1, 1, 1))
    d = torch.nn.functional.pad(depth, (1, 1, 1, 1))
    ok = mask.clone()
    for dy, dx in ((0, 1), (2, 1), (1, 0), (1, 2)):
        nm = m[dy:dy + mask.shape[0], dx:dx + mask.shape[1]]
        nd = d[dy:dy + mask.shape[0], dx:dx + mask.shape[1]]
        ok &= nm & ((nd - depth).abs() < 0.05 * depth)
    return ok


def _psnr(a, b):
    return -10 * math.log10(float(((a - b) ** 2).mean()) + 1e-20)


def _plane(z=0.0, size=4.0, flip=False, **kw):
    v, f, uv = P.grid_plane(size=(size, size), center=(0.0, 0.0, z))
    return Mesh(v, f.flip(1) if flip else f, uv=uv, **kw)


def test_depth_and_mask_match_reference(odd_camera, box_and_sphere_scene):
    res = GLRenderer().render(box_and_sphere_scene, odd_camera)
    verts = torch.cat([m.vertices for m in box_and_sphere_scene.meshes])
    n0 = box_and_sphere_scene.meshes[0].vertices.shape[0]
    faces = torch.cat([box_and_sphere_scene.meshes[0].faces, box_and_sphere_scene.meshes[1].faces + n0])
    ref = rasterize(verts, faces, odd_camera)
    rm, rd = ref["mask"][0], ref["depth"][0]
    assert res.depth.dtype == torch.float32 and res.depth.shape == (48, 72) and res.rgb.shape == (48, 72, 3)
    iou = (res.mask & rm).sum() / (res.mask | rm).sum()
    assert iou >= 0.99
    inner = _interior(rm, rd) & _interior(res.mask, res.depth)
    assert inner.sum() > 200
    rel = ((res.depth - rd).abs() / rd)[inner]
    assert rel.max() <= 1e-4
    assert (res.depth[~res.mask] == 0).all() and (res.normal[~res.mask] == 0).all()


def test_unlit_texture_matches_reference(odd_camera, textured_sphere):
    mesh = Mesh(textured_sphere.vertices, textured_sphere.faces, uv=textured_sphere.uv,
                texture=textured_sphere.texture, material=Material.unlit())
    res = GLRenderer().render(Scene([mesh], background=(0.1, 0.2, 0.3)), odd_camera)
    ref = shade_unlit(mesh, odd_camera, background=(0.1, 0.2, 0.3))[0]
    fr = rasterize(mesh.vertices, mesh.faces, odd_camera)
    inner = _interior(fr["mask"][0], fr["depth"][0]) & res.mask
    assert _psnr(res.rgb[inner], ref[inner]) >= 35
    assert _psnr(res.rgb, ref) >= 25  # silhouette pixels included
    bg = res.rgb[~res.mask & ~fr["mask"][0]]
    torch.testing.assert_close(bg, torch.tensor([0.1, 0.2, 0.3]).expand(bg.shape[0], 3))


def test_unlit_vertex_colors_and_constant(odd_camera):
    v, f, _ = P.uv_sphere(rings=16, segments=32)
    col = (v * 0.5 + 0.5).clamp(0, 1)
    mesh = Mesh(v, f, vertex_colors=col, material=Material.unlit())
    res = GLRenderer().render(Scene([mesh]), odd_camera)
    fr = rasterize(v, f, odd_camera)
    ref = shade_unlit(mesh, odd_camera, frags=fr)[0]
    inner = _interior(fr["mask"][0], fr["depth"][0]) & res.mask
    assert _psnr(res.rgb[inner], ref[inner]) >= 35
    res = GLRenderer().render(Scene([Mesh(v, f, material=Material.unlit((0.25, 0.5, 1.0)))]), odd_camera)
    torch.testing.assert_close(res.rgb[res.mask], torch.tensor([0.25, 0.5, 1.0]).expand(int(res.mask.sum()), 3))


def test_vertices_land_where_gl_draws_them(odd_camera):
    """Tiny camera-facing squares around points that project to known pixel centres light exactly those pixels."""
    E = odd_camera.world_from_cam[0]
    K = odd_camera.K[0]
    targets = [(3, 2), (40, 7), (70, 45), (0, 47), (31, 21), (55, 30)]  # (u, v): corners, near (cx, cy)
    verts, faces = [], []
    for k, (u, v) in enumerate(targets):
        z = 2.0 + 0.3 * k
        x, y = (u - K[0, 2]) / K[0, 0] * z, (v - K[1, 2]) / K[1, 1] * z
        hx, hy = 0.3 * z / K[0, 0], 0.3 * z / K[1, 1]  # 0.3 pixel half-size
        quad = torch.tensor([[x - hx, y - hy, z], [x + hx, y - hy, z], [x + hx, y + hy, z], [x - hx, y + hy, z]])
        verts.append(quad @ E[:3, :3].T + E[:3, 3])
        faces.append(torch.tensor([[0, 1, 2], [0, 2, 3]]) + 4 * k)
        centre_world = torch.tensor([[x, y, z]]) @ E[:3, :3].T + E[:3, 3]
        pix, pz = odd_camera.project(centre_world)
        torch.testing.assert_close(pix[0, 0], torch.tensor([float(u), float(v)]), atol=1e-3, rtol=0)
    res = GLRenderer().render(Scene([Mesh(torch.cat(verts), torch.cat(faces))]), odd_camera)
    want = torch.zeros(48, 72, dtype=torch.bool)
    for u, v in targets:
        want[v, u] = True  # row v (0 = top), column u
    assert torch.equal(res.mask, want)
    for k, (u, v) in enumerate(targets):
        assert abs(float(res.depth[v, u]) - (2.0 + 0.3 * k)) < 1e-5


def test_projection_matrix_maps_pixel_centres():
    K = torch.tensor([[50.0, 0.0, 10.3], [0.0, 40.0, 7.9], [0.0, 0.0, 1.0]])
    P_ = projection_matrix(K, 24, 16, 0.5, 10.0)
    X = torch.tensor([[(0 - 10.3) / 50 * 2, (0 - 7.9) / 40 * 2, 2.0, 1.0],        # pixel (0, 0) at z = 2
                      [(23 - 10.3) / 50 * 0.5, (15 - 7.9) / 40 * 0.5, 0.5, 1.0],  # last pixel at near
                      [0.0, 0.0, 10.0, 1.0]], dtype=torch.float64)                # far
    c = X @ P_.T
    ndc = c[:, :3] / c[:, 3:]
    win_x, win_y = (ndc[:, 0] + 1) / 2 * 24, (ndc[:, 1] + 1) / 2 * 16
    torch.testing.assert_close(win_x[:2], torch.tensor([0.5, 23.5], dtype=torch.float64), atol=1e-6, rtol=0)
    torch.testing.assert_close(win_y[:2], torch.tensor([0.5, 15.5], dtype=torch.float64), atol=1e-6, rtol=0)
    torch.testing.assert_close(ndc[1:, 2], torch.tensor([-1.0, 1.0], dtype=torch.float64))


def _top_camera(W=32, H=24, height=3.0):
    return Camera.look_at((0.0, 0.0, height), (0.0, 0.0, 0.0), up=(0.0, 1.0, 0.0), fov_x_deg=40, width=W, height=H)


def test_lambert_directional_light():
    albedo = (0.6, 0.5, 0.4)
    d = torch.tensor([0.3, -0.2, -1.0])
    scene = Scene([_plane(material=Material.diffuse(albedo))], [Light.directional(d.tolist(), (2.0, 3.0, 4.0))])
    res = GLRenderer().render(scene, _top_camera())
    cos = float(-d[2] / d.norm())
    want = linear_to_srgb(srgb_to_linear(torch.tensor(albedo)) / math.pi * torch.tensor([2.0, 3.0, 4.0]) * cos)
    assert res.mask.all()
    torch.testing.assert_close(res.rgb, want.expand(24, 32, 3), atol=2e-5, rtol=0)
    torch.testing.assert_close(res.normal, torch.tensor([0.0, 0.0, 1.0]).expand(24, 32, 3))


def test_lambert_point_light_at_known_distance():
    albedo = (0.8, 0.8, 0.8)
    lp = torch.tensor([0.4, -0.3, 1.5])
    scene = Scene([_plane(material=Material.diffuse(albedo))], [Light.point(lp.tolist(), (5.0, 5.0, 5.0))])
    cam = _top_camera()
    res = GLRenderer().render(scene, cam)
    origin, dirs = cam.pixel_rays()
    pts = origin[0] + dirs[0] * (-origin[0, 2] / dirs[0, ..., 2])[..., None]  # ray hits on z = 0, [H, W, 3]
    to_l = lp - pts
    d2 = (to_l ** 2).sum(-1, keepdim=True)
    E = 5.0 / d2 * (to_l[..., 2:] / d2.sqrt())
    want = linear_to_srgb(srgb_to_linear(torch.tensor(albedo)) / math.pi * E)
    torch.testing.assert_close(res.rgb, want, atol=1e-4, rtol=0)


def test_environment_emitter_and_rough_materials_as_diffuse():
    cam = _top_camera()
    env = Scene([_plane(material=Material.diffuse((0.5, 0.5, 0.5)))], [Light.environment((0.3, 0.6, 0.9))])
    want = linear_to_srgb(srgb_to_linear(torch.tensor(0.5)) * torch.tensor([0.3, 0.6, 0.9]))
    torch.testing.assert_close(GLRenderer().render(env, cam).rgb, want.expand(24, 32, 3), atol=2e-5, rtol=0)
    sky = GLRenderer().render(Scene([_plane(z=10.0)], [Light.environment((0.3, 0.6, 0.9))], background=(1, 0, 0)), cam)
    assert not sky.mask.any()  # nothing hit: the environment shows, not the background colour
    torch.testing.assert_close(sky.rgb, linear_to_srgb(torch.tensor([0.3, 0.6, 0.9])).expand(24, 32, 3))
    emit = Scene([_plane(material=Material.emitter((0.2, 0.4, 0.6), intensity=2.0))])
    want = linear_to_srgb(srgb_to_linear(torch.tensor([0.2, 0.4, 0.6])) * 2.0)
    torch.testing.assert_close(GLRenderer().render(emit, cam).rgb, want.expand(24, 32, 3), atol=2e-5, rtol=0)
    light = [Light.directional((0.0, 0.0, -1.0))]
    a = GLRenderer().render(Scene([_plane(material=Material.diffuse((1, 1, 1)))], light), cam)
    b = GLRenderer().render(Scene([_plane(material=Material.rough_conductor())], light), cam)
    torch.testing.assert_close(a.rgb, b.rgb)


def test_area_light_is_a_one_sided_point_light_at_its_centre():
    cam = _top_camera(W=33, H=25, height=4.0)  # the centre pixel sees the origin
    for normal, lit in (((0.0, 0.0, -1.0), True), ((0.0, 0.0, 1.0), False)):
        light = Light.area((0.0, 0.0, 2.0), normal, (0.1, 0.2), (100.0, 100.0, 100.0))
        res = GLRenderer().render(Scene([_plane(material=Material.diffuse((1, 1, 1)))], [light]), cam)
        want = linear_to_srgb(torch.tensor(1.0 / math.pi * 100.0 * 0.02 / 4.0)) if lit else torch.tensor(0.0)
        torch.testing.assert_close(res.rgb[12, 16], want.expand(3), atol=1e-4, rtol=0)


def test_both_windings_render_with_normals_toward_the_viewer():
    cam_below = Camera.look_at((0.0, 0.0, -3.0), (0.0, 0.0, 0.0), up=(0.0, 1.0, 0.0), fov_x_deg=40, width=32, height=24)
    light = [Light.directional((0.0, 0.0, 1.0), (3.0, 3.0, 3.0))]  # shines up, onto the back side
    for flip in (False, True):
        for cam in (_top_camera(), cam_below):
            res = GLRenderer().render(Scene([_plane(flip=flip)], light), cam)
            assert res.mask.all()
            toward = torch.tensor([0.0, 0.0, 1.0 if cam is not cam_below else -1.0])
            torch.testing.assert_close(res.normal, toward.expand(24, 32, 3))
            lit = cam is cam_below
            assert (res.rgb > 0.1).all() == lit and (res.rgb == 0).all() == (not lit)


def test_smooth_normals_of_a_sphere(odd_camera):
    v, f, _ = P.uv_sphere(rings=48, segments=96)
    res = GLRenderer().render(Scene([Mesh(v, f)]), odd_camera)
    origin, dirs = odd_camera.pixel_rays()
    pts = origin[0] + dirs[0] * (res.depth / (dirs[0] @ odd_camera.cam_from_world[0, 2, :3]))[..., None]
    analytic = pts / pts.norm(dim=-1, keepdim=True)
    cos = (res.normal * analytic).sum(-1)[res.mask]
    assert cos.min() > 0.999
    torch.testing.assert_close(res.normal.norm(dim=-1)[res.mask], torch.ones(int(res.mask.sum())))


def test_batched_cameras_match_single_renders(textured_sphere):
    """11 cameras: more than the ring of framebuffers, so some are read back after later ones were drawn."""
    cams = Camera.orbit(11, 3.5, width=24, height=20)
    mesh = Mesh(textured_sphere.vertices, textured_sphere.faces, uv=textured_sphere.uv,
                texture=textured_sphere.texture, material=Material.unlit())
    scene = Scene([mesh], [Light.point((2.0, 0.0, 2.0))])
    res = GLRenderer().render(scene, cams)
    assert res.rgb.shape == (11, 20, 24, 3) and res.depth.shape == (11, 20, 24)
    assert res.mask.shape == (11, 20, 24) and res.normal.shape == (11, 20, 24, 3)
    for i in range(11):
        one = GLRenderer().render(scene, cams[i])
        assert torch.equal(one.rgb, res.rgb[i]) and torch.equal(one.depth, res.depth[i])
        assert torch.equal(one.normal, res.normal[i]) and torch.equal(one.mask, res.mask[i])


def test_empty_scene_and_mesh_without_faces(odd_camera):
    for scene in (Scene(background=(0.3, 0.2, 0.1)),
                  Scene([Mesh(torch.rand(5, 3), torch.zeros(0, 3, dtype=torch.int64))], background=(0.3, 0.2, 0.1)),
                  Scene([_plane(z=10.0)], background=(0.3, 0.2, 0.1))):  # a plane behind the camera
        res = GLRenderer().render(scene, _top_camera())
        assert not res.mask.any() and (res.depth == 0).all() and (res.normal == 0).all()
        torch.testing.assert_close(res.rgb, torch.tensor([0.3, 0.2, 0.1]).expand(24, 32, 3))


def test_one_texel_and_large_textures():
    cam = _top_camera()
    one = _plane(texture=torch.tensor([[[0.2, 0.7, 0.9]]]), material=Material.unlit())
    torch.testing.assert_close(GLRenderer().render(Scene([one]), cam).rgb, torch.tensor([0.2, 0.7, 0.9]).expand(24, 32, 3))
    two = _plane(size=2.0, texture=torch.tensor([[[0.0, 0.0, 0.0], [1.0, 1.0, 1.0]]]), material=Material.unlit())
    res = GLRenderer().render(Scene([two]), cam)
    ref = shade_unlit(two, cam)[0]
    assert (res.rgb - ref)[res.mask].abs().max() < 2 / 255  # bilinear between texel centres, clamped at the edges
    h, w = 2048, 1536
    yy, xx = torch.meshgrid(torch.linspace(0, 1, h), torch.linspace(0, 1, w), indexing="ij")
    tex = torch.stack([xx, yy, 0.5 * (xx + yy)], -1)
    big = _plane(size=2.0, texture=tex, material=Material.unlit())
    res = GLRenderer().render(Scene([big]), cam)
    ref = shade_unlit(big, cam)[0]
    m = res.mask & _interior(res.mask, res.depth)
    assert _psnr(res.rgb[m], ref[m]) >= 35
    # orientation: v = 0 (texture row 0, green 0) is the plane's +y edge, which is the image top for this camera
    assert res.rgb[m][:, 1].mean() > 0.3 and float(res.rgb[2, 16, 1]) < float(res.rgb[21, 16, 1])


def test_no_gl_object_leak_over_1000_renders(textured_sphere):
    renderer = GLRenderer()
    v, f, uv = P.box()
    scene = Scene([Mesh(v, f, uv=uv, texture=torch.rand(4, 4, 3), material=Material.unlit()),
                   Mesh(v + 2.0, f, vertex_colors=torch.rand(v.shape[0], 3))], [Light.point((3.0, 3.0, 3.0))])
    cams = [Camera.look_at((4.0, 1.0, 2.0), (0.0, 0.0, 0.0), width=4 + k, height=4) for k in range(6)]
    for k in range(12):  # warm up: programs, every framebuffer size (more sizes than the cache keeps)
        renderer.render(scene, cams[k % 6])
    GLRenderer.rasterize_uv(scene.meshes[0], 8)
    before = count_live_gl_objects()
    for k in range(1000):
        GLRenderer().render(scene, cams[k % 6])
    GLRenderer.rasterize_uv(scene.meshes[0], 8)
    assert count_live_gl_objects() == before
    assert before["buffer"] < 10 and before["texture"] < 30


def test_rasterize_uv_gives_surface_points_at_texel_centres():
    mesh = _plane(size=4.0)  # uv = (x / 4 + 0.5, 0.5 - y / 4)
    pos, nrm, mask = GLRenderer.rasterize_uv(mesh, (6, 8))
    assert pos.shape == (6, 8, 3) and nrm.shape == (6, 8, 3) and mask.shape == (6, 8) and mask.all()
    r, c = torch.meshgrid(torch.arange(6.0), torch.arange(8.0), indexing="ij")
    u, v = (c + 0.5) / 8, (r + 0.5) / 6
    want = torch.stack([(u - 0.5) * 4, (0.5 - v) * 4, torch.zeros_like(u)], -1)
    torch.testing.assert_close(pos, want, atol=1e-5, rtol=0)
    torch.testing.assert_close(nrm, torch.tensor([0.0, 0.0, 1.0]).expand(6, 8, 3))
    half = Mesh(mesh.vertices, mesh.faces[:1], uv=mesh.uv)  # one triangle covers half the square
    _, _, m = GLRenderer().rasterize_uv(half, 16)
    assert 0.4 < m.float().mean() < 0.6


def test_outputs_are_detached_float32(odd_camera):
    v, f, _ = P.box()
    res = GLRenderer().render(Scene([Mesh(v.clone().requires_grad_(True), f)]), odd_camera)
    assert res.mask.dtype == torch.bool
    for t in (res.rgb, res.depth, res.normal):
        assert t.dtype == torch.float32 and not t.requires_grad


def test_bad_input_raises():
    cam = _top_camera()
    with pytest.raises(RenderInputError):
        GLRenderer().render("scene", cam)
    with pytest.raises(RenderInputError):
        GLRenderer().render(Scene(), "camera")
    with pytest.raises(RenderInputError):
        GLRenderer().render(Scene([_plane()], [Light.point((0, 0, 1))] * 40), cam)
    with pytest.raises(RenderInputError):
        GLRenderer(near=-1.0)
    with pytest.raises(RenderInputError):
        GLRenderer(near=2.0, far=1.0)
    with pytest.raises(RenderInputError):
        GLRenderer.rasterize_uv(Mesh(*P.box()[:2]), 8)  # no uv
    with pytest.raises(RenderInputError):
        GLRenderer.rasterize_uv(_plane(), (0, 4))
    with pytest.raises(RenderInputError):
        GLRenderer.rasterize_uv(_plane(), 4.5)
    with pytest.raises(RenderInputError):
        Mesh(torch.zeros(4, 2), torch.zeros(1, 3, dtype=torch.int64))
    with pytest.raises(RenderInputError):
        _plane(texture=torch.zeros(4, 4, 4))
    with pytest.raises(RenderInputError):
        Camera(torch.eye(3), torch.eye(4), 8, 8)  # cam_from_world must be [3, 4]


def test_one_context_shared_and_robust_to_another_current_context():
    import moderngl

    from renderers.gl import gl_state
    cam = _top_camera()
    a = GLRenderer().render(Scene([_plane()], [Light.directional((0, 0, -1))]), cam)
    st = gl_state()
    other = moderngl.create_context(standalone=True, backend="egl", libgl="libGL.so.1", libegl="libEGL.so.1")
    try:
        b = GLRenderer().render(Scene([_plane()], [Light.directional((0, 0, -1))]), cam)
    finally:
        other.release()
    assert gl_state() is st
    assert torch.equal(a.rgb, b.rgb)


def test_oversized_texture_raises_without_leaking():
    from renderers.gl import gl_state
    cam = _top_camera()
    GLRenderer().render(Scene([_plane(), _plane(z=0.5)]), cam)
    before = count_live_gl_objects()
    too_wide = torch.zeros(1, gl_state().max_size + 1, 3)
    with pytest.raises(RenderInputError, match="texture"):
        GLRenderer().render(Scene([_plane(), _plane(z=0.5, texture=too_wide)]), cam)
    assert count_live_gl_objects() == before


def test_supersampling_is_a_box_filter_with_centre_aovs():
    """A white plane whose right edge falls a sixth of a pixel left of column 10's centre: with 3 x 3 samples at
    offsets (-1/3, 0, 1/3), a third of that pixel is white (in linear light); its centre (mask, depth) is not."""
    K = torch.tensor([[20.0, 0.0, 9.7], [0.0, 20.0, 5.5], [0.0, 0.0, 1.0]])
    cam = Camera(K, torch.eye(4)[:3], 16, 12)  # at the origin, looking along +z
    z = 2.0
    x_edge = (10.0 - 1.0 / 6.0 - 9.7) / 20.0 * z
    v = torch.tensor([[-5.0, -5, z], [x_edge, -5, z], [x_edge, 5, z], [-5.0, 5, z]])
    scene = Scene([Mesh(v, torch.tensor([[0, 1, 2], [0, 2, 3]]), material=Material.unlit((1.0, 1.0, 1.0)))])
    one = GLRenderer().render(scene, cam)
    res = GLRenderer(supersample=3).render(scene, cam)
    assert torch.equal(res.mask, one.mask) and torch.equal(res.depth, one.depth)
    assert res.mask[:, :10].all() and not res.mask[:, 10:].any()
    torch.testing.assert_close(res.rgb[:, :10], torch.ones(12, 10, 3))
    torch.testing.assert_close(res.rgb[:, 10], linear_to_srgb(torch.tensor(1.0 / 3.0)).expand(12, 3))
    assert (res.rgb[:, 11:] == 0).all()
    with pytest.raises(RenderInputError):
        GLRenderer(supersample=2)


def _fresh(mesh: Mesh) -> Mesh:
    """A new Mesh object holding copies of `mesh`'s values (nothing of it can be resident yet)."""
    return Mesh(mesh.vertices.clone(), mesh.faces.clone(), uv=mesh.uv.clone(), texture=mesh.texture.clone(),
                material=mesh.material, closed=mesh.closed)


def test_resident_mesh_follows_every_changed_vertex_and_texel():
    """The same Mesh rendered again after one vertex or one texel changed in place (through torch, through a
    numpy view that torch's version counter never sees, and by swapping the tensor) renders exactly as a new
    Mesh with those values, and differs from the render before the change."""
    cam = _top_camera()
    g = torch.Generator().manual_seed(0)
    mesh = _plane(size=2.0, texture=torch.rand(4, 4, 3, generator=g), material=Material.unlit())
    scene = Scene([mesh])
    gl = GLRenderer()

    def check_changed(before):
        after = gl.render(scene, cam)
        want = gl.render(Scene([_fresh(mesh)]), cam)
        for name in ("rgb", "depth", "mask", "normal"):
            assert torch.equal(getattr(after, name), getattr(want, name)), name
        assert not (torch.equal(after.rgb, before.rgb) and torch.equal(after.depth, before.depth))
        return after

    r = gl.render(scene, cam)
    mesh.texture[1, 2] = 1.0 - mesh.texture[1, 2]                              # one texel, in place (torch)
    r = check_changed(r)
    mesh.texture.numpy()[2, 1, 0] = 1.0 - mesh.texture.numpy()[2, 1, 0]        # one texel, behind torch's back
    r = check_changed(r)
    mesh.vertices[0, 2] += 0.5                                                  # one vertex, in place
    r = check_changed(r)
    mesh.vertices.numpy()[3, 2] -= 0.25                                         # one vertex, through numpy
    r = check_changed(r)
    mesh.texture = torch.rand(8, 8, 3, generator=g)                             # a new texture of another size
    check_changed(r)


def test_resident_resources_live_as_long_as_the_mesh():
    """A rendered mesh keeps its buffers and texture between calls (rendering it again makes nothing new) and they
    are released once the mesh is gone."""
    cam = _top_camera()
    GLRenderer().render(Scene([_plane(texture=torch.rand(4, 4, 3))]), cam)   # warm-up: programs, framebuffers
    GLRenderer.rasterize_uv(_plane(), 8)
    empty = count_live_gl_objects()
    mesh = _plane(texture=torch.rand(4, 4, 3), material=Material.unlit())
    GLRenderer().render(Scene([mesh]), cam)
    kept = count_live_gl_objects()
    assert kept["buffer"] == empty["buffer"] + 2 and kept["texture"] == empty["texture"] + 1
    assert kept["vertex_array"] == empty["vertex_array"] + 1
    for _ in range(3):
        GLRenderer().render(Scene([mesh]), cam)
        GLRenderer.rasterize_uv(mesh, 8)  # the UV pass shares the buffers (one more vertex array)
    assert count_live_gl_objects() == {**kept, "vertex_array": kept["vertex_array"] + 1}
    del mesh
    assert count_live_gl_objects() == empty


def test_closed_mesh_culls_back_faces_to_the_same_image():
    """From outside, a closed sphere renders exactly as the open one; from inside a closed box nothing of the box
    is drawn (its faces all face away), while the open box shows its inside."""
    v, f, uv = P.uv_sphere(radius=1.0, rings=12, segments=24)
    tex = torch.rand(8, 8, 3, generator=torch.Generator().manual_seed(1))
    cams = Camera.orbit(3, 3.0, width=40, height=30)
    light = [Light.point((2.0, -2.0, 2.0))]
    a = GLRenderer().render(Scene([Mesh(v, f, uv=uv, texture=tex)], light), cams)
    b = GLRenderer().render(Scene([Mesh(v, f, uv=uv, texture=tex, closed=True)], light), cams)
    for name in ("rgb", "depth", "mask", "normal"):
        assert torch.equal(getattr(a, name), getattr(b, name)), name
    bv, bf, _ = P.box(size=(4.0, 4.0, 4.0))
    inside = Camera.look_at((0.0, 0.0, 0.5), (1.0, 0.3, 0.2), width=16, height=12)
    assert GLRenderer().render(Scene([Mesh(bv, bf)]), inside).mask.all()
    assert not GLRenderer().render(Scene([Mesh(bv, bf, closed=True)]), inside).mask.any()


def test_normals_off_and_an_extra_channel_leave_the_rest_as_it_was(box_and_sphere_scene):
    """normals=False and a channel (per vertex on one mesh, a texture on another, none on a third) change nothing
    of rgb / depth / mask, bit for bit, over more cameras than the framebuffer ring and with supersampling; the
    channel is exactly what rendering it as an unlit mesh's colour gives, and 0 where no mesh with one is hit."""
    g = torch.Generator().manual_seed(3)
    sphere, box = box_and_sphere_scene.meshes
    sv, sf, suv = P.uv_sphere(radius=0.5, rings=10, segments=20, center=(-0.9, -0.7, 0.2))
    tex = torch.rand(8, 16, 3, generator=g)
    textured = Mesh(sv, sf, uv=suv, texture=tex, material=Material.unlit(), name="textured")
    scene = Scene([sphere, box, textured], [Light.point((2.0, 1.0, 3.0))], background=(0.2, 0.1, 0.3))
    per_vertex = torch.rand(sphere.vertices.shape[0], generator=g)
    texels = torch.rand(5, 7, generator=g)
    cams = Camera.orbit(10, 3.2, elevation_deg=25.0, width=40, height=28)
    for ss in (1, 3):
        gl = GLRenderer(supersample=ss)
        full = gl.render(scene, cams)
        lean = gl.render(scene, cams, normals=False, channel=[per_vertex, None, texels])
        assert lean.normal is None and full.channel is None and lean.channel.shape == (10, 28, 40)
        for name in ("rgb", "depth", "mask"):
            assert torch.equal(getattr(lean, name), getattr(full, name)), (ss, name)
        both = gl.render(scene, cams, channel=[per_vertex, None, texels])      # the channel beside the normal
        assert torch.equal(both.normal, full.normal) and torch.equal(both.channel, lean.channel)
        # the channel as colours: the sphere's values as vertex colours, the texels as a texture, the box black
        as_colour = Scene([Mesh(sphere.vertices, sphere.faces, vertex_colors=per_vertex[:, None].expand(-1, 3),
                                material=Material.unlit()),
                           Mesh(box.vertices, box.faces, material=Material.unlit((0.0, 0.0, 0.0))),
                           Mesh(sv, sf, uv=suv, texture=texels[..., None].expand(-1, -1, 3),
                                material=Material.unlit())])
        want = gl.render(as_colour, cams).rgb[..., 0]
        assert torch.equal(lean.channel, want), ss
        if ss == 1:  # (supersampled, the channel is a box filter's mean, like rgb, and mask the centre's)
            assert (lean.channel[~lean.mask] == 0).all() and lean.channel[lean.mask].max() > 0.5
            first = lean
    one = GLRenderer().render(scene, cams[4], normals=False, channel=[per_vertex, None, texels])  # one camera
    assert one.normal is None and torch.equal(one.channel, first.channel[4])
    per_vertex[:] = 1.0 - per_vertex                                             # resident: a changed value shows
    again = GLRenderer().render(scene, cams[4], normals=False, channel=[per_vertex, None, texels])
    assert not torch.equal(again.channel, one.channel) and torch.equal(again.rgb, one.rgb)


def test_bad_channel_raises(odd_camera, textured_sphere):
    scene = Scene([Mesh(textured_sphere.vertices, textured_sphere.faces, name="plain")])
    gl = GLRenderer()
    for channel, words in ((torch.rand(5), "one entry"), ([torch.rand(3)], "expected shape"),
                           ([torch.rand(4, 4)], "needs the mesh's uv"),
                           ([torch.rand(2, 2, 2)], r"expected \[V\] values"),
                           ([torch.full((textured_sphere.vertices.shape[0],), float("nan"))], "non-finite")):
        with pytest.raises(RenderInputError, match=words):
            gl.render(scene, odd_camera, channel=channel)


def test_normals_are_uploaded_when_a_pass_first_reads_them(textured_sphere):
    """A mesh first drawn by a pass that reads no normal (unlit, normals=False: none are computed) and then by
    one that does (the normal output, then Lambert shading) renders exactly as a mesh new to both."""
    cams = Camera.orbit(3, 3.0, width=32, height=24)
    m = textured_sphere
    unlit = Mesh(m.vertices, m.faces, uv=m.uv, texture=m.texture, material=Material.unlit())
    gl = GLRenderer()
    lean = gl.render(Scene([unlit]), cams, normals=False)
    full = gl.render(Scene([unlit]), cams)
    fresh = GLRenderer().render(Scene([_fresh(unlit)]), cams)
    assert torch.equal(full.normal, fresh.normal) and torch.equal(lean.rgb, fresh.rgb)
    assert full.normal[full.mask].norm(dim=-1).sub(1).abs().max() < 1e-4
    lit = Mesh(m.vertices, m.faces, uv=m.uv, texture=m.texture)
    light = [Light.point((2.0, -2.0, 2.0))]
    gl.render(Scene([lit], light), cams, normals=False)                       # Lambert reads them anyway
    assert torch.equal(gl.render(Scene([lit], light), cams).rgb,
                       GLRenderer().render(Scene([_fresh(lit)], light), cams).rgb)
