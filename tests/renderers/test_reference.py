"""The pure-torch reference rasteriser: analytic cases, conventions, speed, errors."""
import time

import pytest
import torch

from renderers import Camera, Material, Mesh, RenderInputError
from renderers import primitives as P
from renderers.reference import bilinear_sample, rasterize, shade_unlit


def _front_camera(W=16, H=12, K=None):
    K = torch.tensor([[20.0, 0.0, 7.2], [0.0, 18.0, 5.4], [0.0, 0.0, 1.0]]) if K is None else K
    return Camera(K, torch.eye(4)[:3], W, H)  # at the origin looking along +z


def test_project_equals_pinhole_formula(odd_camera):
    pts = torch.tensor([[0.1, -0.2, 0.3], [0.5, 0.4, -0.2], [-0.3, 0.2, 0.1]])
    pix, z = odd_camera.project(pts)
    E, K = odd_camera.cam_from_world[0], odd_camera.K[0]
    pc = pts @ E[:, :3].T + E[:, 3]
    u = K[0, 0] * pc[:, 0] / pc[:, 2] + K[0, 2]
    v = K[1, 1] * pc[:, 1] / pc[:, 2] + K[1, 2]
    torch.testing.assert_close(pix[0], torch.stack([u, v], -1))
    torch.testing.assert_close(z[0], pc[:, 2])


def test_plane_depth_bary_and_face_ids():
    cam = _front_camera()
    v = torch.tensor([[-5.0, -5, 2], [5, -5, 2], [5, 5, 2], [-5, 5, 2]])
    f = torch.tensor([[0, 1, 2], [0, 2, 3]])
    fr = rasterize(v, f, cam)
    assert fr["depth"].shape == (1, 12, 16) and fr["bary"].shape == (1, 12, 16, 3)
    assert fr["mask"].all() and (fr["face_id"] >= 0).all()
    torch.testing.assert_close(fr["depth"], torch.full((1, 12, 16), 2.0))
    torch.testing.assert_close(fr["bary"].sum(-1), torch.ones(1, 12, 16))
    # the interpolated point is the pixel centre's ray at z = 2
    pts = (v[f[fr["face_id"][0]]] * fr["bary"][0][..., None]).sum(-2)  # [H, W, 3]
    pix, _ = cam.project(pts.reshape(-1, 3))
    vv, uu = torch.meshgrid(torch.arange(12.0), torch.arange(16.0), indexing="ij")
    torch.testing.assert_close(pix[0], torch.stack([uu, vv], -1).reshape(-1, 2), atol=1e-4, rtol=0)


def test_nearest_surface_wins_and_behind_camera_is_ignored():
    cam = _front_camera()
    quad = torch.tensor([[-9.0, -9, 0], [9, -9, 0], [9, 9, 0], [-9, 9, 0]])
    f = torch.tensor([[0, 1, 2], [0, 2, 3]])
    v = torch.cat([quad + torch.tensor([0, 0, 3.0]), quad + torch.tensor([0, 0, 1.5]), quad - torch.tensor([0, 0, 1.0])])
    faces = torch.cat([f, f + 4, f + 8])
    fr = rasterize(v, faces, cam)
    torch.testing.assert_close(fr["depth"], torch.full((1, 12, 16), 1.5))
    assert set(fr["face_id"].unique().tolist()) <= {2, 3}


def test_triangle_crossing_the_camera_plane():
    cam = _front_camera()
    # a floor plane y = 1 reaching from behind the camera to far ahead: visible in the lower rows only
    v = torch.tensor([[-50.0, 1, -5], [50, 1, -5], [50, 1, 50], [-50, 1, 50]])
    fr = rasterize(v, torch.tensor([[0, 1, 2], [0, 2, 3]]), cam)
    rows = fr["mask"][0].any(1)
    cy, fy = 5.4, 18.0
    assert not rows[:6].any() and rows[6:].all()  # rows below the horizon v > cy (+ the 50-unit far edge)
    vv = torch.arange(6, 12.0)
    torch.testing.assert_close(fr["depth"][0, 6:, 8], fy * 1.0 / (vv - cy))  # z = fy * y / (v - cy)


def test_speed_64px_4k_triangles(odd_camera):
    v, f, _ = P.uv_sphere(rings=32, segments=64)  # 3968 triangles
    cam = Camera(odd_camera.K, odd_camera.cam_from_world[0], 64, 64)
    t = time.perf_counter()
    fr = rasterize(v, f, cam)
    assert time.perf_counter() - t < 2.0
    assert fr["mask"].any()


def test_bilinear_sample_conventions():
    tex = torch.arange(2 * 3 * 3, dtype=torch.float32).reshape(2, 3, 3)
    # texel (row r, col c) centre at ((c + 0.5) / w, (r + 0.5) / h), v down from the first row
    r, c = torch.meshgrid(torch.arange(2), torch.arange(3), indexing="ij")
    uv = torch.stack([(c + 0.5) / 3, (r + 0.5) / 2], -1)
    torch.testing.assert_close(bilinear_sample(tex, uv), tex)
    mid = bilinear_sample(tex, torch.tensor([[1.0 / 3, 0.25]]))  # halfway between cols 0 and 1 of row 0
    torch.testing.assert_close(mid[0], 0.5 * (tex[0, 0] + tex[0, 1]))
    edge = bilinear_sample(tex, torch.tensor([[0.0, 0.0], [1.0, 1.0]]))  # clamp to edge
    torch.testing.assert_close(edge, torch.stack([tex[0, 0], tex[1, 2]]))


def test_shade_unlit_sources():
    cam = _front_camera()
    v = torch.tensor([[-5.0, -5, 2], [5, -5, 2], [5, 5, 2], [-5, 5, 2]])
    f = torch.tensor([[0, 1, 2], [0, 2, 3]])
    col = torch.tensor([[0.2, 0.4, 0.6]]).expand(4, 3)
    rgb = shade_unlit(Mesh(v, f, vertex_colors=col, material=Material.unlit()), cam)
    torch.testing.assert_close(rgb, torch.tensor([0.2, 0.4, 0.6]).expand(1, 12, 16, 3))
    rgb = shade_unlit(Mesh(v, f, material=Material.unlit((0.1, 0.9, 0.3))), cam)
    torch.testing.assert_close(rgb, torch.tensor([0.1, 0.9, 0.3]).expand(1, 12, 16, 3))


def test_empty_and_batched():
    cam = Camera.orbit(3, 4.0, width=10, height=8)
    fr = rasterize(torch.zeros(0, 3), torch.zeros(0, 3, dtype=torch.int64), cam)
    assert fr["mask"].shape == (3, 8, 10) and not fr["mask"].any()
    assert (fr["depth"] == 0).all() and (fr["face_id"] == -1).all()
    v, f, _ = P.box()
    fr = rasterize(v, f, cam)
    for i in range(3):
        one = rasterize(v, f, cam[i])
        torch.testing.assert_close(one["depth"][0], fr["depth"][i])


@pytest.mark.parametrize("args", [
    (torch.zeros(4, 2), torch.zeros(1, 3, dtype=torch.int64)),
    (torch.zeros(4, 3), torch.zeros(1, 4, dtype=torch.int64)),
    (torch.zeros(4, 3), torch.tensor([[0, 1, 7]])),
])
def test_bad_shapes_raise(args):
    with pytest.raises(RenderInputError):
        rasterize(*args, _front_camera())
    with pytest.raises(RenderInputError):
        rasterize(torch.zeros(3, 3), torch.tensor([[0, 1, 2]]), "not a camera")
