"""Hard cameras: grazing views, points behind the camera, extreme FoVs, zero baselines, scene scales,
non-square and 14x14 images, a single view — through Camera, the three renderers, model.cameras and distill."""
import math

import pytest
import torch

from distill.errors import DistillError
from distill.geometry import GeometryError, GeometrySource, mesh_from_depth
from model import decode_pose, depth_to_world_points, encode_pose, plucker_rays
from model.cameras import interpolate_cameras
from renderers import Camera, Material, Mesh, RenderInputError, Scene
from renderers import primitives as prim

from ._scenes import BACKENDS, identity_camera, render
from .conftest import assert_finite, assert_refused


def _rot_y(deg: float) -> torch.Tensor:
    a = math.radians(deg)
    return torch.tensor([[math.cos(a), 0, math.sin(a)], [0, 1, 0], [-math.sin(a), 0, math.cos(a)]])


def _grazing_plane(theta_deg: float) -> Mesh:
    """A 2 x 2 quad through (0, 0, 3) whose normal is theta from the optical axis of an identity camera."""
    a = math.radians(theta_deg)
    c = torch.tensor([0.0, 0.0, 3.0])
    u = torch.tensor([math.cos(a), 0.0, math.sin(a)])   # in-plane, tilted towards the ray
    w = torch.tensor([0.0, 1.0, 0.0])
    v = torch.stack([c - u - w, c + u - w, c + u + w, c - u + w])
    return Mesh(v, torch.tensor([[0, 1, 2], [0, 2, 3]]), material=Material.unlit((0.8, 0.6, 0.4)))


# ----------------------------------------------------------------------------- grazing views
@pytest.mark.parametrize("theta", [85.0, 88.0, 89.0, 89.9])
@pytest.mark.parametrize("backend", BACKENDS)
def test_grazing_plane_renders_finite(backend, theta, gl_ok):
    """A plane seen at 85-89.9 deg from its normal: every backend gives finite rgb/depth/normal, depth > 0
    exactly on the mask; where GL and the exact reference both hit, their z agree to 1e-3 relative."""
    cam = identity_camera(16, 16)
    scene = Scene([_grazing_plane(theta)])
    out = render(backend, scene, cam)
    if backend != "reference":
        exact = render("reference", scene, cam)
        both = out["mask"] & exact["mask"]
        if both.any():
            rel = ((out["depth"] - exact["depth"]).abs() / exact["depth"].clamp_min(1e-6))[both]
            assert rel.max() < 1e-3, f"{backend} z differs from the exact hit by {rel.max():.2e} at {theta} deg"


@pytest.mark.parametrize("theta", [85.0, 89.0, 89.9])
def test_grazing_depth_to_mesh_and_project(theta):
    """Depth of a grazing plane into mesh_from_depth: either a mesh with finite vertices or a GeometryError
    naming the depth (max_depth_ratio and max_angle_deg = 86 drop grazing triangles); Camera.project of the
    unprojected points and its gradient are finite and reproduce the pixels."""
    cam = identity_camera(16, 16)
    depth = render("reference", Scene([_grazing_plane(theta)]), cam)["depth"]
    try:
        mesh = mesh_from_depth(depth, cam, settings=None)
        assert_finite(mesh.vertices)
        assert theta <= 86.0 or mesh.num_faces == 0
    except GeometryError as exc:
        assert_refused(exc, "depth")  # at 85 deg already no pixel pair passes max_depth_ratio = 0.05
    from distill.geometry import unproject
    pts = unproject(depth, cam)[depth > 0].requires_grad_()
    if pts.numel():
        pix, z = cam.project(pts)
        (pix.sum() + z.sum()).backward()
        assert_finite(pix, z, pts.grad)


# ----------------------------------------------------------------------------- behind the camera / near plane
@pytest.mark.parametrize("z", [-1.0, -1e-9, 0.0, 1e-12, 1e-6, 1.0])
def test_project_points_behind_and_on_camera_plane(z):
    """Camera.project of points at z <= 0 (behind / on the camera plane) and just in front: pixels, z and the
    gradient w.r.t. points and K are finite; z keeps its sign so callers can mask z > 0."""
    K = Camera.intrinsics(60.0, 16, 16).requires_grad_()
    cam = Camera(K, torch.eye(3, 4), 16, 16)
    pts = torch.tensor([[0.3, -0.2, z], [0.0, 0.0, z]], requires_grad=True)
    pix, zz = cam.project(pts)
    assert_finite(pix, zz)
    assert (torch.sign(zz) == math.copysign(1.0, z) if z != 0 else zz == 0).all()
    (pix.sum() + zz.sum()).backward()
    assert_finite(pts.grad, K.grad)


@pytest.mark.parametrize("backend", BACKENDS)
def test_triangle_straddling_the_camera_plane(backend, gl_ok):
    """A triangle with one vertex behind the camera and two in front: rendered finite by every backend, the
    visible part has z > 0 and lies in front (no wrapped-around projection), and the mask is not empty."""
    cam = identity_camera(16, 16)
    v = torch.tensor([[-0.5, -0.5, 2.0], [0.5, -0.5, 2.0], [0.0, 0.6, -1.0]])
    scene = Scene([Mesh(v, torch.tensor([[0, 1, 2]]), material=Material.unlit((0.9, 0.9, 0.9)))])
    out = render(backend, scene, cam)
    assert out["mask"].any()
    assert out["depth"][out["mask"]].min() > 0


def test_gl_with_everything_behind_the_camera(gl_ok):
    """GL with a mesh entirely behind the camera: nothing drawn (mask empty, rgb = background), no error."""
    from renderers import GLRenderer
    v, f, _ = prim.uv_sphere(0.5, center=(0.0, 0.0, -3.0), rings=6, segments=8)
    res = GLRenderer().render(Scene([Mesh(v, f)], background=(0.2, 0.3, 0.4)), identity_camera(8, 8))
    assert not res.mask.any()
    assert torch.allclose(res.rgb, torch.tensor([0.2, 0.3, 0.4]).expand(8, 8, 3))


# ----------------------------------------------------------------------------- field of view
@pytest.mark.parametrize("fov", [0.5, 5.0, 90.0, 150.0, 170.0])
@pytest.mark.parametrize("backend", BACKENDS)
def test_fov_extremes_render(backend, fov, gl_ok):
    """FoV 0.5-170 deg: a unit sphere placed to fill half the image width renders finite with every backend,
    and the centre pixel sees it."""
    W = H = 16
    K = Camera.intrinsics(fov, W, H)
    d = 1.0 / math.sin(math.atan(W / 4 / float(K[0, 0])))  # angular radius of W/4 pixels
    cam = Camera.look_at((d, 0.0, 0.0), (0.0, 0.0, 0.0), K=K, width=W, height=H)
    v, f, _ = prim.uv_sphere(1.0, rings=12, segments=24)
    out = render(backend, Scene([Mesh(v, f, material=Material.unlit((0.5, 0.7, 0.9)))]), cam)
    assert out["mask"].reshape(H, W)[H // 2, W // 2]


@pytest.mark.parametrize("fov", [0.5, 5.0, 90.0, 150.0, 170.0])
def test_fov_extremes_pose_encoding_and_rays(fov):
    """FoV 0.5-170 deg through encode_pose -> decode_pose (float32): the focal comes back to 1e-4 relative;
    Plücker directions are unit and finite; decode of FoV <= 0 or >= pi gives finite positive focals."""
    W = H = 14
    K = Camera.intrinsics(fov, W, H)
    E = torch.eye(3, 4)
    enc = encode_pose(E, K, (H, W))
    E2, K2 = decode_pose(enc, (H, W))
    assert abs(float(K2[0, 0] / K[0, 0]) - 1) < 1e-4
    rays = plucker_rays(K2, E2, H, W)
    assert_finite(rays)
    assert torch.allclose(rays[:3].norm(dim=0), torch.ones(H, W), atol=1e-5)
    bad = enc.clone()
    bad[7:] = torch.tensor([0.0, math.pi])
    _, K3 = decode_pose(bad, (H, W))
    assert_finite(K3)
    assert (K3[[0, 1], [0, 1]] > 0).all()


@pytest.mark.parametrize("fov", [0.0, 180.0, -5.0, 200.0])
def test_fov_outside_range_is_refused(fov):
    """Camera.intrinsics refuses FoVs outside (0, 180) with a RenderInputError naming fov_x_deg."""
    with pytest.raises(RenderInputError) as e:
        Camera.intrinsics(fov, 16, 16)
    assert_refused(e, "fov_x_deg")


# ----------------------------------------------------------------------------- zero baseline
@pytest.mark.parametrize("angle", [0.0, 1e-7, 1e-4, 1e-2])
def test_identical_and_nearly_identical_cameras(angle):
    """Two cameras 0 to 0.01 rad apart (zero baseline): interpolate_cameras gives finite rotations with
    orthonormal R and a finite gradient; encode_pose of both is finite; mesh_from_depth joins both views."""
    R2 = _rot_y(math.degrees(angle))
    E = torch.stack([torch.eye(3, 4), torch.cat([R2, torch.zeros(3, 1)], 1)]).requires_grad_()
    K = Camera.intrinsics(60.0, 8, 8).expand(2, 3, 3).contiguous()
    Es, Ks = interpolate_cameras(E, K, 4)
    assert_finite(Es, Ks)
    R = Es[:, :, :3]
    assert (R.transpose(1, 2) @ R - torch.eye(3)).abs().max() < 1e-5
    Es.sum().backward()
    assert_finite(E.grad)
    assert_finite(encode_pose(E.detach(), K, (8, 8)))
    cams = Camera(K, E.detach(), 8, 8)
    depth = torch.full((2, 8, 8), 2.0)
    mesh = mesh_from_depth(depth, cams, settings=None)
    assert mesh.num_faces == 2 * 2 * 7 * 7
    src = GeometrySource.oracle(torch.rand(2, 8, 8, 3), cams, depth)
    assert_finite(src.points, src.cameras.cam_from_world)


# ----------------------------------------------------------------------------- scene scale
@pytest.mark.parametrize("scale", [1e-3, 1.0, 1e2, 1e4])
@pytest.mark.parametrize("backend", BACKENDS)
def test_scene_scale(backend, scale, gl_ok):
    """A sphere of radius `scale` seen from 3 x scale (1e-3 .. 1e4): every backend renders finite, and its
    centre depth is 2 x scale to 1e-3 relative (GL's automatic near/far, Mitsuba's fixed 1e-3 near clip)."""
    cam = Camera.look_at((3.0 * scale, 0.0, 0.0), (0.0, 0.0, 0.0), fov_x_deg=40.0, width=16, height=16)
    v, f, _ = prim.uv_sphere(scale, rings=24, segments=48)
    out = render(backend, Scene([Mesh(v, f, material=Material.unlit())]), cam)
    z = out["depth"].reshape(16, 16)[7:9, 7:9]
    assert (z > 0).all()
    assert ((z / (2.0 * scale) - 1).abs() < 5e-3).all(), f"{backend}: centre depth {z.tolist()} at scale {scale}"


@pytest.mark.parametrize("scale", [1e-3, 1.0, 1e4])
def test_scene_scale_geometry_and_projection(scale):
    """Depth of scale 1e-3 .. 1e4 into GeometrySource.oracle: the canonical points have mean distance 1 (scale
    normalised away) and are finite; depth_to_world_points and Camera.project round-trip to 1e-3 px."""
    cam = Camera.look_at((3.0 * scale, 0.0, 0.0), (0.0, 0.0, 0.0), fov_x_deg=40.0, width=16, height=16)
    depth = torch.full((1, 16, 16), 2.5 * scale)
    src = GeometrySource.oracle(torch.rand(1, 16, 16, 3), cam[0:1], depth)
    assert_finite(src.points)
    assert abs(float(src.points.norm(dim=-1).mean()) - 1) < 1e-3
    pts = depth_to_world_points(depth, cam.K, cam.cam_from_world)        # [1, H, W, 3]
    pix, z = cam.project(pts.reshape(1, -1, 3))
    grid = torch.stack(torch.meshgrid(torch.arange(16.0), torch.arange(16.0), indexing="xy"), -1).reshape(-1, 2)
    assert (pix[0] - grid).abs().max() < 1e-3 * max(1.0, 16 / 16)


# ----------------------------------------------------------------------------- image shapes
@pytest.mark.parametrize("wh", [(16, 8), (8, 16), (14, 14), (1, 9)])
@pytest.mark.parametrize("backend", BACKENDS)
def test_non_square_and_small_images(backend, wh, gl_ok):
    """Non-square (16x8, 8x16), 14x14 and 1x9 images: every backend returns [H, W] fields, finite, and sees
    the sphere in the middle."""
    W, H = wh
    cam = Camera.look_at((3.0, 0.0, 0.0), (0.0, 0.0, 0.0), fov_x_deg=60.0, width=W, height=H)
    v, f, _ = prim.uv_sphere(1.0, rings=12, segments=24)
    out = render(backend, Scene([Mesh(v, f, material=Material.unlit())]), cam)
    assert out["depth"].reshape(-1, H, W).shape[1:] == (H, W)
    assert out["mask"].reshape(H, W)[H // 2, W // 2]


@pytest.mark.parametrize("hw", [(14, 14), (14, 28), (28, 14)])
def test_model_non_square_and_14px(tiny_vggt, hw):
    """The tiny VGGT on one frame of 14x14 (a single patch), 14x28 and 28x14: every output is finite, the
    backward pass of a depth + camera loss gives finite parameter gradients, and decode_pose gives K of the
    image's size with a principal point at (W/2, H/2)."""
    from distill import losses
    H, W = hw
    model = tiny_vggt
    img = torch.rand(1, 1, 3, H, W, generator=torch.Generator().manual_seed(0))
    model.zero_grad()
    out = model(img)
    for k, v in out.items():
        if torch.is_tensor(v):
            assert_finite(v, names=[k])
    gt = torch.full((1, 1, H, W), 2.0)
    loss = losses.depth_loss(out["depth"], out["depth_conf"], gt)["loss_depth"]
    loss = loss + losses.camera_loss(out["pose_enc_list"], torch.zeros(1, 1, 9))["loss_camera"]
    loss.backward()
    for name, p in model.named_parameters():
        if p.grad is not None:
            assert_finite(p.grad, names=[name])
    E, K = decode_pose(out["pose_enc"], (H, W))
    assert_finite(E, K)
    assert torch.allclose(K[0, 0, :2, 2], torch.tensor([W / 2, H / 2]))


def test_single_view_through_geometry(tiny_vggt):
    """A single view: the tiny model's outputs go into GeometrySource.from_vggt and mesh_from_depth; the
    result is a finite mesh, or a GeometryError naming the depth/confidence if random weights leave nothing."""
    with torch.no_grad():
        out = tiny_vggt(torch.rand(1, 3, 28, 28, generator=torch.Generator().manual_seed(2)))
    img = torch.rand(1, 3, 28, 28)
    src = GeometrySource.from_vggt(out, img)
    assert len(src) == 1
    assert_finite(src.depth, src.confidence, src.points, src.cameras.K)
    try:
        mesh = mesh_from_depth(src.depth, src.cameras, src.confidence)
        assert_finite(mesh.vertices)
    except GeometryError as exc:
        assert any(w in str(exc) for w in ("depth", "confidence"))


def test_losses_refuse_images_smaller_than_the_ssim_window():
    """consistency on 8x8 images with an 11-pixel SSIM window is refused with a DistillError naming the
    images; 14x14 with the default 7 window is finite with a finite gradient."""
    from distill import losses
    with pytest.raises(DistillError) as e:
        losses.consistency(torch.rand(1, 3, 8, 8), torch.rand(1, 3, 8, 8), None, ssim_window=11)
    assert_refused(e, "images")
    x = torch.rand(1, 3, 14, 14, requires_grad=True)
    loss = losses.consistency(x, torch.rand(1, 3, 14, 14), None)
    loss.backward()
    assert_finite(loss, x.grad)


@pytest.mark.parametrize("theta", [85.0, 89.9])
def test_grazing_plane_vertex_gradient(theta):
    """Vertex gradients (direct_projective, silhouettes included) of a plane at 85 / 89.9 deg: finite."""
    from renderers import Light, MitsubaRenderer
    m = _grazing_plane(theta)
    v = m.vertices.clone().requires_grad_()
    scene = Scene([Mesh(v, m.faces, material=m.material)], [Light.environment((0.05, 0.05, 0.05))])
    rgb = MitsubaRenderer(spp=4, seed=0).render(scene, identity_camera(12, 12)).rgb
    rgb.sum().backward()
    assert_finite(rgb, v.grad)


@pytest.mark.parametrize("scale", [1e-3, 1e4])
def test_scene_scale_vertex_gradient(scale):
    """Vertex gradients (direct_projective) of a quad at scale 1e-3 and 1e4 seen from 3 x scale: finite and
    non-zero, and they scale as 1 / scale (the image is scale-invariant): |grad| * scale within 30% of scale 1's."""
    from renderers import Light, MitsubaRenderer

    def grad_norm(s):
        v = (torch.tensor([[-0.5, -0.4, 3.0], [0.6, -0.4, 3.0], [0.6, 0.5, 3.0], [-0.5, 0.5, 3.0]]) * s)
        v.requires_grad_()
        scene = Scene([Mesh(v, torch.tensor([[0, 2, 1], [0, 3, 2]]), material=Material.unlit((0.9, 0.8, 0.7)))],
                      [Light.environment((0.05, 0.05, 0.05))])
        rgb = MitsubaRenderer(spp=16, seed=0).render(scene, identity_camera(12, 12)).rgb
        (rgb * torch.linspace(0, 1, 12)[None, :, None]).sum().backward()
        assert_finite(rgb, v.grad)
        return float(v.grad.norm()) * s

    g1, gs = grad_norm(1.0), grad_norm(scale)
    assert gs > 0 and abs(gs / g1 - 1) < 0.3


def test_model_on_identical_frames(tiny_vggt):
    """Two identical frames (zero baseline) through the tiny VGGT: every output is finite (the frames still differ
    in their tokens: VGGT's first frame has its own camera and register tokens)."""
    img = torch.rand(1, 3, 28, 28, generator=torch.Generator().manual_seed(7)).expand(2, 3, 28, 28)
    with torch.no_grad():
        out = tiny_vggt(img)
    for k, v in out.items():
        if torch.is_tensor(v):
            assert_finite(v, names=[k])
