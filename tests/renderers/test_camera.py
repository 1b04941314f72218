"""Camera: construction, rigs, projection against the pinhole formula, and input errors."""
import math

import pytest
import torch

from renderers import Camera, RenderInputError


def test_projection_equals_pinhole_formula():
    g = torch.Generator().manual_seed(0)
    K = torch.tensor([[120.0, 0.0, 30.3], [0.0, 110.0, 41.7], [0.0, 0.0, 1.0]])
    cam = Camera.look_at([2.0, -3.0, 1.5], [0.1, 0.2, 0.3], K=K, width=64, height=80)
    pts = torch.randn(50, 3, generator=g) * 0.5
    uv, z = cam.project(pts)
    R, t = cam.cam_from_world[0, :, :3].double(), cam.cam_from_world[0, :, 3].double()
    pc = pts.double() @ R.T + t
    u = 120.0 * pc[:, 0] / pc[:, 2] + 30.3
    v = 110.0 * pc[:, 1] / pc[:, 2] + 41.7
    assert torch.allclose(uv[0, :, 0].double(), u, atol=1e-3) and torch.allclose(uv[0, :, 1].double(), v, atol=1e-3)
    assert torch.allclose(z[0].double(), pc[:, 2], atol=1e-5)


def test_look_at_axes_and_orbit():
    cam = Camera.look_at([3.0, 0.0, 0.0], [0.0, 0.0, 0.0], up=(0, 0, 1))
    R = cam.cam_from_world[0, :, :3]
    assert torch.allclose(R[2], torch.tensor([-1.0, 0, 0]), atol=1e-6)  # forward
    assert torch.allclose(R[1], torch.tensor([0.0, 0, -1]), atol=1e-6)  # image down = world down
    orb = Camera.orbit(8, 5.0, elevation_deg=20)
    assert len(orb) == 8 and orb.batched
    assert torch.allclose(orb.centers.norm(dim=-1), torch.full((8,), 5.0), atol=1e-4)
    _, z = orb.project(torch.zeros(1, 3))
    assert torch.allclose(z, torch.full((8, 1), 5.0), atol=1e-4)
    ff = Camera.forward_facing(5, [0.0, -4.0, 1.0], [0.0, 0.0, 0.5], spread=0.5)
    assert len(ff) == 5


def test_pixel_rays_pass_through_projected_points():
    cam = Camera.orbit(2, 4.0, width=16, height=12)
    o, d = cam.pixel_rays()
    p = o[:, None, None, :] + 3.0 * d  # points along the rays
    uv, z = cam.project(p.reshape(2, -1, 3))
    v, u = torch.meshgrid(torch.arange(12.0), torch.arange(16.0), indexing="ij")
    assert torch.allclose(uv.reshape(2, 12, 16, 2), torch.stack([u, v], -1).expand(2, 12, 16, 2), atol=1e-3)


def test_fov_and_intrinsics():
    K = Camera.intrinsics(90.0, 100, 50)
    assert K[0, 0].item() == pytest.approx(50.0) and K[0, 2].item() == pytest.approx(49.5)
    cam = Camera(K, torch.eye(4)[:3], 100, 50)
    assert math.degrees(cam.fov_x.item()) == pytest.approx(90.0, abs=1e-4)


@pytest.mark.parametrize("K,E,msg", [
    (torch.eye(3)[:2], torch.eye(4)[:3], "K"),
    (torch.eye(3), torch.eye(4), "cam_from_world"),
    (torch.eye(3), torch.cat([torch.eye(3) * 2, torch.zeros(3, 1)], 1), "rotation"),
    (torch.eye(3), torch.cat([torch.diag(torch.tensor([1.0, 1, -1])), torch.zeros(3, 1)], 1), "rotation"),
    (torch.tensor([[float("nan"), 0, 0], [0, 1, 0], [0, 0, 1]]), torch.eye(4)[:3], "non-finite"),
    (torch.tensor([[-1.0, 0, 0], [0, 1, 0], [0, 0, 1]]), torch.eye(4)[:3], "positive"),
])
def test_bad_inputs_raise(K, E, msg):
    with pytest.raises(RenderInputError, match=msg):
        Camera(K, E, 8, 8)


def test_square_pixels_required_where_asked():
    cam = Camera(torch.tensor([[100.0, 0, 4], [0, 90.0, 4], [0, 0, 1]]), torch.eye(4)[:3], 8, 8)
    with pytest.raises(RenderInputError, match="square pixels"):
        cam.require_square_pixels("MitsubaRenderer")
    Camera.look_at([1.0, 1, 1], [0.0, 0, 0]).require_square_pixels("MitsubaRenderer")
