"""Pose encoding round trips, unprojection against an analytic plane, Plücker rays."""
import math

import pytest
import torch

from model import decode_pose, depth_to_world_points, encode_pose, plucker_rays, world_from_cam
from model.cameras import _quat_to_rotation, _rotation_to_quat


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
