"""Pose encoding round trips, unprojection against an analytic plane, Plücker rays, camera paths (through key
cameras, orbits, offsets)."""
import math

import pytest
import torch

from model import decode_pose, depth_to_world_points, encode_pose, plucker_rays, world_from_cam
from model.cameras import (_quat_to_rotation, _rotation_to_quat, camera_path, interpolate_cameras, offset_cameras,
                           orbit_cameras)


def random_rotations(n, generator):
    q = torch.randn(n, 4, generator=generator, dtype=torch.float64)
    return _quat_to_rotation(q / q.norm(dim=-1, keepdim=True))


def random_cameras(n, seed=0):
    g = torch.Generator().manual_seed(seed)
    R = random_rotations(n, g)
    # include rotations near 180 degrees about each axis (the other quaternion branches)
    R[:3] = torch.diag_embed(torch.tensor([[1.0, -1, -1], [-1, 1, -1], [-1, -1, 1]], dtype=torch.float64))
    t = torch.randn(n, 3, 1, generator=g, dtype=torch.float64)
    return torch.cat((R, t), dim=-1)


def test_pose_encoding_round_trip_float64():
    h, w = 350, 518
    cam = random_cameras(64).reshape(4, 16, 3, 4)
    fx = torch.rand(4, 16, dtype=torch.float64) * 500 + 100
    fy = fx * (1 + 0.1 * torch.rand(4, 16, dtype=torch.float64))
    K = torch.zeros(4, 16, 3, 3, dtype=torch.float64)
    K[..., 0, 0], K[..., 1, 1], K[..., 0, 2], K[..., 1, 2], K[..., 2, 2] = fx, fy, w / 2, h / 2, 1
    enc = encode_pose(cam, K, (h, w))
    assert enc.shape == (4, 16, 9) and enc.dtype == torch.float64
    assert (enc[..., 6] >= 0).all()  # w >= 0
    assert torch.allclose(enc[..., 3:7].norm(dim=-1), torch.ones(4, 16, dtype=torch.float64))
    cam2, K2 = decode_pose(enc, (h, w))
    assert cam2.dtype == K2.dtype == torch.float64
    assert torch.allclose(cam2, cam, atol=1e-12) and torch.allclose(K2, K, atol=1e-9)
    assert torch.allclose(encode_pose(cam2, K2, (h, w)), enc, atol=1e-12)


def test_pose_encoding_fields_and_principal_point():
    enc = torch.tensor([1.0, 2.0, 3.0, 0.0, 0.0, 0.0, 1.0, math.pi / 2, math.pi / 3])
    cam, K = decode_pose(enc, (100, 200))
    assert torch.allclose(cam, torch.tensor([[1.0, 0, 0, 1], [0, 1, 0, 2], [0, 0, 1, 3]]))
    assert torch.allclose(K, torch.tensor([[100 / math.tan(math.pi / 6), 0, 100], [0, 50.0, 50], [0, 0, 1]]))
    # the quaternion need not be unit; XYZW order: 90 degrees about z
    rz = decode_pose(torch.tensor([0, 0, 0, 0, 0, 2.0, 2.0, 1, 1]), (10, 10))[0][:, :3]
    assert torch.allclose(rz, torch.tensor([[0.0, -1, 0], [1, 0, 0], [0, 0, 1]]), atol=1e-6)


def test_quaternion_extreme_scales():
    q = torch.tensor([0.1, -0.2, 0.3, 0.9])
    ref = _quat_to_rotation(q)
    for scale in (1e-30, 1e30):
        assert torch.allclose(_quat_to_rotation(q * scale), ref, atol=1e-6)
    assert torch.equal(_quat_to_rotation(torch.zeros(4)), torch.eye(3))


def test_quaternion_sign_and_bad_shapes():
    q = _rotation_to_quat(torch.eye(3)[None])
    assert torch.equal(q, torch.tensor([[0.0, 0, 0, 1]]))
    with pytest.raises(ValueError, match="cam_from_world"):
        encode_pose(torch.eye(3), torch.eye(3), (4, 4))
    with pytest.raises(ValueError, match="pose_enc"):
        decode_pose(torch.zeros(2, 8), (4, 4))


def test_world_from_cam_inverts():
    cam = random_cameras(8, seed=2)
    inv = world_from_cam(cam)
    bottom = torch.tensor([0, 0, 0, 1.0], dtype=torch.float64).expand(8, 1, 4)
    a, b = torch.cat((cam, bottom), 1), torch.cat((inv, bottom), 1)
    assert torch.allclose(a @ b, torch.eye(4, dtype=torch.float64).expand(8, 4, 4), atol=1e-12)


def plane_depth(K, cam, n, d, h, w):
    """z-depth of the world plane n.X = d seen by camera cam (analytic ray-plane intersection)."""
    pose = world_from_cam(cam)
    R, o = pose[:, :3], pose[:, 3]
    v, u = torch.meshgrid(torch.arange(h, dtype=K.dtype), torch.arange(w, dtype=K.dtype), indexing="ij")
    ray_cam = torch.stack(((u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], torch.ones_like(u)), -1)
    ray_world = ray_cam @ R.T
    return (d - n @ o) / (ray_world @ n)  # ray parameter along a z=1 ray is the z-depth


def test_unprojection_lands_on_analytic_plane():
    h, w = 12, 17
    K = torch.tensor([[20.0, 0, 8.5], [0, 22.0, 6.0], [0, 0, 1]], dtype=torch.float64)
    ang = 0.3
    R = torch.tensor([[math.cos(ang), 0, math.sin(ang)], [0, 1, 0], [-math.sin(ang), 0, math.cos(ang)]],
                     dtype=torch.float64)
    cam = torch.cat((R, torch.tensor([[0.2], [-0.1], [0.5]], dtype=torch.float64)), dim=1)
    n = torch.tensor([0.1, -0.2, 1.0], dtype=torch.float64)
    n = n / n.norm()
    d = 4.0
    depth = plane_depth(K, cam, n, d, h, w)
    assert (depth > 0).all()
    pts = depth_to_world_points(depth[..., None], K, cam)  # the model's [H, W, 1] layout
    assert pts.shape == (h, w, 3)
    assert torch.allclose(pts @ n, torch.full((h, w), d, dtype=torch.float64), atol=1e-10)
    # reprojection gives the pixel grid back (pixel centres at integer coordinates)
    cam_pts = pts @ cam[:, :3].T + cam[:, 3]
    uv = (cam_pts @ K.T)[..., :2] / cam_pts[..., 2:]
    v, u = torch.meshgrid(torch.arange(h, dtype=torch.float64), torch.arange(w, dtype=torch.float64), indexing="ij")
    assert torch.allclose(uv, torch.stack((u, v), -1), atol=1e-9)
    batched = depth_to_world_points(depth.expand(2, 3, h, w), K.expand(2, 3, 3, 3), cam.expand(2, 3, 3, 4))
    assert batched.shape == (2, 3, h, w, 3) and torch.allclose(batched[1, 2], pts)
    with pytest.raises(ValueError, match="depth"):
        depth_to_world_points(depth[None, None], K, cam)


def test_plucker_rays():
    h, w = 5, 7
    cam = random_cameras(3, seed=7)[:, :, :]
    K = torch.tensor([[9.0, 0, 3.5], [0, 9.0, 2.5], [0, 0, 1]], dtype=torch.float64).expand(3, 3, 3)
    rays = plucker_rays(K, cam, h, w)
    assert rays.shape == (3, 6, h, w)
    d, m = rays[:, :3], rays[:, 3:]
    assert torch.allclose(d.norm(dim=1), torch.ones(3, h, w, dtype=torch.float64))
    assert torch.allclose((d * m).sum(1), torch.zeros(3, h, w, dtype=torch.float64), atol=1e-12)
    # every ray passes through its pixel's unprojection at depth 2: moment = X x d for any point X on the ray
    pts = depth_to_world_points(torch.full((3, h, w), 2.0, dtype=torch.float64), K, cam).movedim(-1, 1)
    assert torch.allclose(torch.linalg.cross(pts, d, dim=1), m, atol=1e-10)
    # the direction points from the camera centre to that point
    centre = world_from_cam(cam)[:, :, 3][..., None, None]
    to_pt = pts - centre
    assert torch.allclose(to_pt / to_pt.norm(dim=1, keepdim=True), d, atol=1e-12)
    # identity camera: the ray of pixel (cx, cy) is +z with zero moment
    K1 = torch.tensor([[9.0, 0, 3.0], [0, 9.0, 2.0], [0, 0, 1]])
    r = plucker_rays(K1, torch.eye(3, 4), h, w)
    assert torch.allclose(r[:, 2, 3], torch.tensor([0.0, 0, 1, 0, 0, 0]))


def test_pose_functions_are_differentiable():
    enc = torch.tensor([0.1, 0.2, 0.3, 0.1, 0.2, 0.3, 0.9, 1.0, 1.2], dtype=torch.float64, requires_grad=True)
    cam, K = decode_pose(enc, (20, 30))
    rays = plucker_rays(K, cam, 4, 5)
    def rays_of(e):
        cam_from_world, intrinsics = decode_pose(e, (20, 30))
        return plucker_rays(intrinsics, cam_from_world, 3, 4)

    assert torch.autograd.gradcheck(rays_of, (enc,))
    assert torch.autograd.gradcheck(lambda e: encode_pose(*decode_pose(e, (20, 30)), (20, 30)), (enc,))
    assert rays.requires_grad


def test_plucker_rays_stay_in_the_cameras_dtype_under_autocast():
    """bf16 autocast (training's amp) used to turn the rotation product into bf16 and break the cross product."""
    from model.cameras import plucker_rays
    K = torch.tensor([[50.0, 0.0, 13.5], [0.0, 50.0, 13.5], [0.0, 0.0, 1.0]])
    E = torch.cat((torch.eye(3), torch.tensor([[0.1], [0.2], [1.5]])), dim=1)
    plain = plucker_rays(K, E, 28, 28)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        mixed = plucker_rays(K, E, 28, 28)
    assert mixed.dtype == torch.float32 and torch.equal(mixed, plain)


def _rot_z(deg):
    a = torch.deg2rad(torch.tensor(float(deg)))
    return torch.tensor([[a.cos(), -a.sin(), 0.0], [a.sin(), a.cos(), 0.0], [0.0, 0.0, 1.0]])


def test_interpolate_cameras():
    R = torch.stack((_rot_z(0), _rot_z(90)))
    cam = torch.cat((R, torch.tensor([[0.0, 0, 0], [1.0, 2, 3]])[..., None]), dim=-1)
    K = torch.stack((torch.eye(3) * 10, torch.eye(3) * 20))
    K[:, 2, 2] = 1
    path, Ks = interpolate_cameras(cam, K, steps=2)
    assert path.shape == (3, 3, 4) and Ks.shape == (3, 3, 3)
    torch.testing.assert_close(path[0], cam[0]), torch.testing.assert_close(path[-1], cam[1])
    torch.testing.assert_close(path[1, :, :3], _rot_z(45), atol=1e-6, rtol=0)
    centres = -(path[:, :, :3].transpose(1, 2) @ path[:, :, 3:])[..., 0]
    torch.testing.assert_close(centres[1], 0.5 * (centres[0] + centres[2]), atol=1e-6, rtol=0)
    assert Ks[1, 0, 0].item() == pytest.approx(15.0)


def test_orbit_and_offset_cameras():
    cam = torch.cat((torch.eye(3), torch.tensor([0.0, 0.0, 2.0])[:, None]), dim=-1)  # looks at (0, 0, 0) from z=-2
    center = torch.zeros(3)
    orbit = orbit_cameras(cam, center, n=4)
    assert orbit.shape == (4, 3, 4)
    torch.testing.assert_close(orbit[0], cam)
    centres = world_from_cam(orbit)[:, :, 3]
    torch.testing.assert_close(centres.norm(dim=-1), torch.full((4,), 2.0))
    torch.testing.assert_close(centres[1], torch.tensor([2.0, 0.0, 0.0]), atol=1e-6, rtol=0)  # 90 deg about up
    torch.testing.assert_close(orbit[:, :, 3], torch.tensor([0.0, 0.0, 2.0]).expand(4, 3), atol=1e-6, rtol=0)
    for m in orbit:  # still a rotation
        torch.testing.assert_close(m[:, :3] @ m[:, :3].T, torch.eye(3), atol=1e-6, rtol=0)
    moved = offset_cameras(cam, torch.tensor([[0.1, 0.0, 0.0]]))
    torch.testing.assert_close(world_from_cam(moved)[0, :, 3], torch.tensor([0.1, 0.0, -2.0]))


def test_camera_path_passes_through_the_key_cameras_with_rotations():
    """Every `steps`-th camera of the path is a key camera (exactly its pose and K), every camera in between a
    rotation (orthonormal, det 1) with centre and K between its neighbours'; loop returns to the first camera."""
    cams = random_cameras(4, seed=3).float()
    K = torch.eye(3).repeat(4, 1, 1) * torch.tensor([100.0, 120.0, 140.0, 160.0])[:, None, None]
    K[:, 2, 2], K[:, 0, 2], K[:, 1, 2] = 1.0, 31.5, 23.5
    steps = 5
    E, Kp = camera_path(cams, K, steps, loop=True)
    assert E.shape == (4 * steps + 1, 3, 4) and Kp.shape == (4 * steps + 1, 3, 3)
    keys = torch.cat([cams, cams[:1]])
    torch.testing.assert_close(E[::steps], keys, atol=1e-6, rtol=0)
    torch.testing.assert_close(Kp[::steps], torch.cat([K, K[:1]]), atol=1e-4, rtol=0)
    R = E[:, :, :3]
    torch.testing.assert_close(R @ R.transpose(1, 2), torch.eye(3).expand_as(R), atol=1e-5, rtol=0)
    torch.testing.assert_close(torch.linalg.det(R), torch.ones(len(R)), atol=1e-5, rtol=0)
    f = Kp[:, 0, 0]
    for i in range(4):  # focal lengths move monotonically from one key to the next
        seg = f[i * steps:(i + 1) * steps + 1]
        d = seg[1:] - seg[:-1]
        assert (d >= -1e-4).all() or (d <= 1e-4).all()
    open_path, _ = camera_path(cams, K, steps)  # without loop: ends at the last key camera
    assert open_path.shape[0] == 3 * steps + 1
    torch.testing.assert_close(open_path[-1], cams[-1], atol=1e-6, rtol=0)


def test_camera_path_of_one_camera_is_a_sideways_sweep():
    cam = random_cameras(4, seed=4)[3:].float()
    K = torch.eye(3)[None] * 50
    K[0, 2, 2] = 1.0
    E, Kp = camera_path(cam, K, 5)
    assert E.shape == (5, 3, 4) and torch.equal(Kp, K.expand(5, 3, 3))
    torch.testing.assert_close(E[:, :, :3], cam[:, :, :3].expand(5, 3, 3))  # orientation kept
    offsets = world_from_cam(E)[:, :, 3] - world_from_cam(cam)[0, :, 3]
    along_x = offsets @ cam[0, 0, :3]  # the camera's own x axis, in the world
    torch.testing.assert_close(along_x, torch.linspace(-0.1, 0.1, 5), atol=1e-6, rtol=0)
    torch.testing.assert_close(offsets.norm(dim=-1), along_x.abs(), atol=1e-6, rtol=0)
    with pytest.raises(ValueError, match="cam_from_world"):
        camera_path(cam[0], K, 5)
