"""float64 torch.autograd.gradcheck of every differentiable torch function we wrote, plus the worst relative error
of the analytic Jacobian against central differences for the gradient-check table (conftest). Inputs stay away
from branch switches (|x| kinks, clamps, the quaternion candidate switch), where no derivative exists.

Camera.project and Mesh normals: renderers store float32 (Camera, Mesh), so they are checked in float32 with
central differences (steps 1e-3 / 1e-2) and 1e-2 tolerances instead."""

import pytest
import torch

from distill import losses
from distill.geometry import unproject
from model import cameras as mc
from model import nvs
from renderers import Camera, Mesh
from renderers.camera import look_at_matrix
from renderers.color import linear_to_srgb, srgb_to_linear
from renderers.reference import bilinear_sample

from .conftest import record_grad

D = torch.float64


def _gen(seed):
    return torch.Generator().manual_seed(seed)


def _rand(*shape, seed=0, lo=0.0, hi=1.0, dtype=D):
    return (lo + (hi - lo) * torch.rand(*shape, generator=_gen(seed), dtype=D)).to(dtype)


def _rotation(seed=0, dtype=D) -> torch.Tensor:
    q = torch.randn(4, generator=_gen(seed), dtype=D)
    return mc._quat_to_rotation(q / q.norm()).to(dtype)


def _pose(seed=0, dtype=D) -> torch.Tensor:
    return torch.cat([_rotation(seed, dtype), _rand(3, 1, seed=seed + 1, lo=-1, hi=1, dtype=dtype)], 1)


def _K(f=20.0, W=8, H=6, dtype=D) -> torch.Tensor:
    return torch.tensor([[f, 0.3, W / 2 - 0.4], [0.0, f * 1.1, H / 2 + 0.3], [0.0, 0.0, 1.0]], dtype=dtype)


def _jac_rel_err(fn, inputs, h=1e-6, floor=1e-6) -> float:
    """max |J_autograd - J_central| / max(max |J_central|, floor) over all outputs (flattened) and inputs (or, for
    inputs of more than 24 numbers, over 6 random directions)."""
    def flat_out(*xs):
        out = fn(*xs)
        out = out if isinstance(out, (tuple, list)) else (out,)
        return torch.cat([o.reshape(-1) for o in out if torch.is_tensor(o) and o.is_floating_point()])

    xs = [x.detach().clone().requires_grad_(x.requires_grad) for x in inputs]
    worst = 0.0
    for i, x in enumerate(xs):
        if not x.requires_grad:
            continue
        jac_a = torch.autograd.functional.jacobian(lambda xi: flat_out(*xs[:i], xi, *xs[i + 1:]), x)
        jac_a = jac_a.reshape(jac_a.shape[0], -1)
        n = x.numel()
        # every coordinate for small inputs; 6 random unit directions (directional derivatives) for large ones
        dirs = torch.eye(n, dtype=x.dtype) if n <= 24 else torch.nn.functional.normalize(
            torch.randn(6, n, generator=_gen(n), dtype=x.dtype), dim=1)
        cols = []
        with torch.no_grad():
            flat = x.detach().reshape(-1)
            for d in dirs:
                fp = flat_out(*xs[:i], (flat + h * d).reshape(x.shape), *xs[i + 1:])
                fm = flat_out(*xs[:i], (flat - h * d).reshape(x.shape), *xs[i + 1:])
                cols.append((fp - fm) / (2 * h))
        jac_n = torch.stack(cols, 1)
        jac_a = jac_a @ dirs.T
        err = float((jac_a - jac_n).abs().max() / jac_n.abs().max().clamp_min(floor))
        worst = max(worst, err)
    return worst


def check(name: str, fn, inputs, *, fast: bool = False, atol=1e-5, rtol=1e-3, threshold=1e-4, table=True):
    """gradcheck (float64) must pass; the central-difference relative error goes into the table."""
    ins = tuple(x.detach().clone().requires_grad_(x.requires_grad) for x in inputs)
    assert torch.autograd.gradcheck(fn, ins, atol=atol, rtol=rtol, fast_mode=fast), name
    if table:
        rel = _jac_rel_err(fn, ins)
        record_grad(name, "smooth (torch)", "float64 gradcheck + central FD", rel, threshold)
        assert rel < threshold, f"{name}: Jacobian relative error {rel:.2e}"


# ----------------------------------------------------------------------------- model.cameras
def test_gradcheck_encode_pose():
    """encode_pose (rotation -> quaternion, focal -> FoV) away from the quaternion branch switch."""
    E, K = _pose(1).requires_grad_(), _K().requires_grad_()
    check("model.encode_pose", lambda E, K: mc.encode_pose(E, K, (6, 8)), (E, K))


@pytest.mark.parametrize("norm", [1.0, 0.05, 30.0])
def test_gradcheck_decode_pose(norm):
    """decode_pose with unit and non-unit quaternions (the normalisation is differentiated too)."""
    enc = torch.tensor([0.1, -0.3, 0.5, 0.3 * norm, -0.2 * norm, 0.5 * norm, 0.7 * norm, 0.9, 1.1], dtype=D)
    check(f"model.decode_pose |q|={norm:g}", lambda e: mc.decode_pose(e, (6, 8)), (enc.requires_grad_(),))


def test_gradcheck_world_from_cam_and_quaternion_helpers():
    """world_from_cam, _quat_to_rotation and _rotation_to_quat (w >= 0 branch, well away from ties)."""
    check("model.world_from_cam", mc.world_from_cam, (_pose(2).requires_grad_(),))
    q = torch.tensor([0.2, -0.4, 0.3, 0.8], dtype=D)
    check("model.cameras._quat_to_rotation", mc._quat_to_rotation, (q.requires_grad_(),))
    check("model.cameras._rotation_to_quat", mc._rotation_to_quat, (_rotation(3).requires_grad_(),))


def test_gradcheck_depth_to_world_points():
    """Unprojection of z-depth: differentiable in depth, K and cam_from_world."""
    depth = _rand(3, 4, seed=4, lo=1.0, hi=3.0).requires_grad_()
    check("model.depth_to_world_points", mc.depth_to_world_points,
          (depth, _K(W=4, H=3).requires_grad_(), _pose(5).requires_grad_()))


def test_gradcheck_plucker_rays():
    """Plücker rays (unit directions and moments) in K and cam_from_world."""
    check("model.plucker_rays", lambda K, E: mc.plucker_rays(K, E, 3, 4),
          (_K(W=4, H=3).requires_grad_(), _pose(6).requires_grad_()))


def test_gradcheck_camera_paths():
    """interpolate_cameras (slerp), orbit_cameras, offset_cameras, camera_path and target_rays."""
    E = torch.stack([_pose(7), _pose(8)]).requires_grad_()
    K = torch.stack([_K(), _K(f=25.0)]).requires_grad_()
    check("model.cameras.interpolate_cameras", lambda E, K: mc.interpolate_cameras(E, K, 3), (E, K))
    check("model.cameras.camera_path", lambda E, K: mc.camera_path(E, K, 2, loop=True), (
        torch.stack([_pose(7), _pose(8), _pose(13)]).requires_grad_(),
        torch.stack([_K(), _K(f=25.0), _K(f=30.0)]).requires_grad_()))
    center = torch.tensor([0.1, 0.2, 0.3], dtype=D, requires_grad=True)
    check("model.cameras.orbit_cameras", lambda E, c: mc.orbit_cameras(E, c, 3, 90.0), (_pose(9).requires_grad_(),
                                                                                        center))
    check("model.cameras.offset_cameras", mc.offset_cameras,
          (_pose(10).requires_grad_(), _rand(2, 3, seed=11, lo=-0.2, hi=0.2).requires_grad_()))
    check("model.nvs.target_rays", lambda K, E: nvs.target_rays(K, E, 3, 4),
          (_K(W=4, H=3)[None, None].requires_grad_(), _pose(12)[None, None].requires_grad_()))


# ----------------------------------------------------------------------------- renderers (pure torch)
def test_gradcheck_srgb_conversions():
    """srgb_to_linear / linear_to_srgb on both sides of the piecewise threshold (not on it)."""
    x = torch.tensor([0.001, 0.002, 0.02, 0.2, 0.5, 0.9, 0.99], dtype=D, requires_grad=True)
    check("renderers.srgb_to_linear", srgb_to_linear, (x,))
    check("renderers.linear_to_srgb", linear_to_srgb, (x,))


def test_gradcheck_bilinear_sample_and_look_at():
    """The reference's bilinear texture lookup (in texture and uv, inside texel cells) and look_at_matrix."""
    tex = _rand(3, 4, 3, seed=13).requires_grad_()
    uv = torch.tensor([[0.3, 0.4], [0.61, 0.2], [0.1, 0.9]], dtype=D, requires_grad=True)
    check("renderers.reference.bilinear_sample", bilinear_sample, (tex, uv))
    eye = torch.tensor([[3.0, 1.0, 1.5]], dtype=D, requires_grad=True)
    target = torch.tensor([[0.1, -0.2, 0.3]], dtype=D, requires_grad=True)
    up = torch.tensor([[0.0, 0.0, 1.0]], dtype=D)
    check("renderers.look_at_matrix", lambda e, t: look_at_matrix(e, t, up), (eye, target))


def _f32_fd_check(name, fn, x, h=1e-2, tol=1e-2):
    """float32: autograd Jacobian against central differences (float32 cannot do a float64 gradcheck)."""
    x = x.detach().float().requires_grad_()
    jac_a = torch.autograd.functional.jacobian(lambda xi: fn(xi).reshape(-1), x).reshape(-1, x.numel())
    cols = []
    with torch.no_grad():
        flat = x.reshape(-1)
        for k in range(flat.numel()):
            p, m = flat.clone(), flat.clone()
            p[k] += h
            m[k] -= h
            cols.append((fn(p.reshape(x.shape)).reshape(-1).double() - fn(m.reshape(x.shape)).reshape(-1).double())
                        / (2 * h))
    jac_n = torch.stack(cols, 1)
    rel = float((jac_a.double() - jac_n).abs().max() / jac_n.abs().max().clamp_min(1e-6))
    record_grad(name, "smooth (torch f32)", f"float32 central FD h={h:g}", rel, tol)
    assert rel < tol, f"{name}: {rel:.2e}"


def test_camera_project_gradient_float32():
    """Camera.project in points, K and cam_from_world (float32: Camera stores float32)."""
    pts = torch.tensor([[0.3, -0.2, 2.5], [-0.4, 0.1, 3.0], [0.0, 0.5, 1.5]])
    K = _K(W=8, H=6, dtype=torch.float32)
    E = _pose(14, torch.float32)
    E[:, 3] = torch.tensor([0.0, 0.0, 0.5])
    cam = Camera(K, E, 8, 6)
    _f32_fd_check("renderers.Camera.project (points)", lambda p: torch.cat([t.reshape(-1) for t in cam.project(p)]),
                  pts, h=1e-3)
    def K_of(k):  # fx, s, cx, fy, cy (Camera refuses any other K entry changing)
        z, o = torch.zeros(()), torch.ones(())
        return torch.stack([k[0], k[1], k[2], z, k[3], k[4], z, z, o]).reshape(3, 3)

    _f32_fd_check("renderers.Camera.project (K)",
                  lambda k: torch.cat([t.reshape(-1) for t in Camera(K_of(k), E, 8, 6).project(pts)]),
                  K.reshape(-1)[[0, 1, 2, 4, 5]], h=1e-2)
    _f32_fd_check("renderers.Camera.project (t)",
                  lambda t: torch.cat([x.reshape(-1) for x in Camera(K, torch.cat([E[:, :3], t[:, None]], 1), 8, 6)
                                      .project(pts)]), E[:, 3], h=1e-3)


def test_mesh_normals_gradient_float32():
    """Mesh.face_normals / vertex_normals in the vertices (float32: Mesh stores float32)."""
    v = torch.tensor([[0.0, 0.0, 0.0], [1.0, 0.1, 0.0], [0.2, 1.0, 0.1], [1.1, 1.2, 0.4]])
    f = torch.tensor([[0, 1, 2], [1, 3, 2]])
    _f32_fd_check("renderers.Mesh.face_normals", lambda x: Mesh(x, f).face_normals(), v, h=1e-3, tol=2e-2)
    _f32_fd_check("renderers.Mesh.vertex_normals", lambda x: Mesh(x, f).vertex_normals(), v, h=1e-3, tol=2e-2)


# ----------------------------------------------------------------------------- distill
def test_gradcheck_image_losses():
    """consistency (masked L1 + SSIM) and photometric in `generated` (float64 stays float64)."""
    x = _rand(1, 3, 8, 8, seed=15).requires_grad_()
    y = _rand(1, 3, 8, 8, seed=16)
    mask = _rand(1, 8, 8, seed=17) > 0.3
    check("distill.losses.consistency", lambda a: losses.consistency(a, y, mask, ssim_window=5), (x,), fast=True)
    check("distill.losses.photometric", lambda a: losses.photometric(a, y, ssim_window=5), (x,), fast=True)


def test_gradcheck_depth_losses():
    """depth_agreement, confidence_regression, depth_loss and points_loss in predictions and confidence
    (confidence inside (1e-6, conf_max), errors away from 0)."""
    p = _rand(1, 4, 5, seed=18, lo=0.5, hi=2.0).requires_grad_()
    t = _rand(1, 4, 5, seed=19, lo=2.5, hi=3.0)
    check("distill.losses.depth_agreement", lambda a: losses.depth_agreement(a, t), (p,))
    err = _rand(1, 4, 5, seed=20, lo=0.1, hi=1.0).requires_grad_()
    conf = _rand(1, 4, 5, seed=21, lo=1.0, hi=5.0).requires_grad_()
    check("distill.losses.confidence_regression",
          lambda e, c: losses.confidence_regression(e, c, torch.ones(1, 4, 5)), (err, conf))
    d = _rand(1, 1, 5, 5, 1, seed=22, lo=0.5, hi=1.5).requires_grad_()
    c = _rand(1, 1, 5, 5, seed=23, lo=1.0, hi=3.0).requires_grad_()
    gt = _rand(1, 1, 5, 5, 1, seed=24, lo=2.0, hi=3.0)
    check("distill.losses.depth_loss", lambda a, b: losses.depth_loss(a, b, gt, scales=2)["loss_depth"], (d, c))
    pts = _rand(1, 1, 4, 4, 3, seed=25).requires_grad_()
    gp = _rand(1, 1, 4, 4, 3, seed=26, lo=2.0, hi=3.0)
    cp = _rand(1, 1, 4, 4, seed=27, lo=1.0, hi=3.0).requires_grad_()
    check("distill.losses.points_loss",
          lambda a, b: losses.points_loss(a, b, gp, torch.ones(1, 1, 4, 4, dtype=torch.bool), scales=2)["loss_points"],
          (pts, cp))


def test_gradcheck_camera_loss():
    """camera_loss over three refinement iterations (gamma weights) in every iteration's encoding."""
    preds = [_rand(1, 2, 9, seed=28 + i, lo=-1, hi=1).requires_grad_() for i in range(3)]
    gt = _rand(1, 2, 9, seed=40, lo=2, hi=3)
    check("distill.losses.camera_loss", lambda a, b, c: losses.camera_loss([a, b, c], gt)["loss_camera"], preds)


def test_gradcheck_geometry_unproject():
    """distill.geometry.unproject (depth -> world points) in the depth, the differentiable part of depth -> mesh
    (mesh_from_depth, fuse_depth and decimate detach: triangulation and Poisson are not differentiable).
    Float64 depth raised a RuntimeError before (float64 points @ the camera's float32 R); it now stays float64."""
    cam = Camera(_K(W=4, H=3, dtype=torch.float32), _pose(41, torch.float32), 4, 3)
    depth = _rand(1, 3, 4, seed=42, lo=1.0, hi=2.0).requires_grad_()
    check("distill.geometry.unproject", lambda d: unproject(d, cam), (depth,))
