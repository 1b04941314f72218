"""distill.geometry: oracle / VGGT sources, grid triangulation that never bridges discontinuities, fusion."""

import pytest
import torch

from renderers import Camera, GLRenderer

from distill._synthetic import box_over_ground, orbit_cameras
from distill.errors import DistillError
from distill.geometry import (FuseSettings, GeometryError, GeometrySource, GridSettings, decimate, fuse_depth,
                              mesh_from_depth, unproject)


@pytest.fixture(scope="module")
def views():
    scene = box_over_ground(texture_size=128)
    cams = orbit_cameras(4, size=128)
    return scene, cams, GLRenderer().render(scene, cams)


def test_oracle_frame_is_first_camera_at_unit_mean_distance(views):
    _, cams, res = views
    src = GeometrySource.oracle(res.rgb, cams, res.depth, res.mask)
    E0 = src.cameras.cam_from_world[0]
    assert torch.allclose(E0, torch.cat([torch.eye(3), torch.zeros(3, 1)], 1), atol=1e-5)
    assert src.points[src.valid].norm(dim=-1).mean().item() == pytest.approx(1.0, abs=1e-4)
    # the same world point seen by camera 3 lands on the same pixel in both frames
    p_world = torch.tensor([[0.3, -0.2, 0.9]])
    pix_a, z_a = cams[3].project(p_world)
    T = src.canonical_from_world
    p_can = p_world @ T[:3, :3].T + T[:3, 3]
    pix_b, z_b = src.cameras[3].project(p_can)
    assert torch.allclose(pix_a, pix_b, atol=1e-3)
    assert z_b.item() == pytest.approx(z_a.item() * src.scale, rel=1e-5)
    # depth scales with the frame, and unprojected canonical depth equals the moved world points
    pw = unproject(res.depth, cams)[res.mask]
    assert torch.allclose(pw @ T[:3, :3].T + T[:3, 3], src.points[src.valid], atol=1e-4)


def test_from_vggt_decodes_cameras_and_keeps_confidence(views):
    from model import encode_pose

    _, cams, res = views
    src = GeometrySource.oracle(res.rgb, cams, res.depth, res.mask)
    H = W = 128
    K = torch.tensor([[110.0, 0, W / 2], [0, 110.0, H / 2], [0, 0, 1]]).expand(len(cams), 3, 3)
    pose = encode_pose(src.cameras.cam_from_world, K, (H, W))
    conf = torch.rand(1, len(cams), H, W, generator=torch.Generator().manual_seed(0)) + 1
    out = {"pose_enc": pose[None], "depth": src.depth[None, ..., None], "depth_conf": conf}
    vg = GeometrySource.from_vggt(out, res.rgb.permute(0, 3, 1, 2)[None])
    assert torch.allclose(vg.cameras.cam_from_world, src.cameras.cam_from_world, atol=1e-5)
    assert torch.allclose(vg.cameras.K, K, atol=1e-4)
    assert torch.allclose(vg.points, unproject(src.depth, vg.cameras), atol=1e-5)
    assert torch.equal(vg.confidence[vg.valid], conf[0][vg.valid])
    with pytest.raises(DistillError, match="pose_enc"):
        GeometrySource.from_vggt({"pose_enc": pose, "depth": out["depth"], "depth_conf": conf}, res.rgb)


def _labels(verts: torch.Tensor) -> torch.Tensor:
    """0 ground (z ~ 0), 1 box (z >= gap), -1 neither (must not exist)."""
    z = verts[:, 2]
    lab = torch.full_like(z, -1, dtype=torch.long)
    lab[z.abs() < 1e-3] = 0
    lab[z > 0.5 - 1e-3] = 1
    return lab


def test_box_over_ground_has_no_bridging_triangle(views):
    _, cams, res = views
    mesh = mesh_from_depth(res.depth, cams, images=res.rgb)
    lab = _labels(mesh.vertices)
    assert (lab >= 0).all()
    fl = lab[mesh.faces]
    assert (fl == 0).all(1).sum() > 10_000 and (fl == 1).all(1).sum() > 2_000
    bridging = (fl.amin(1) != fl.amax(1)).sum().item()
    assert bridging == 0, f"{bridging} triangles join the box and the ground"
    # the triangulation faces its camera (counter-clockwise seen from the viewer)
    assert mesh.vertex_colors is not None and mesh.vertex_colors.shape == mesh.vertices.shape
    # control: with the discontinuity tests switched off the same depth does bridge
    loose = GridSettings(max_depth_ratio=1e9, max_edge_px=1e9, max_angle_deg=90.0, conf_quantile=0.0)
    m2 = mesh_from_depth(res.depth, cams, settings=loose)
    fl2 = _labels(m2.vertices)[m2.faces]
    assert (fl2.amin(1) != fl2.amax(1)).sum() > 50


def test_faces_face_their_camera(views):
    _, cams, res = views
    mesh = mesh_from_depth(res.depth[:1], cams[0])
    n = mesh.face_normals()
    c = mesh.vertices[mesh.faces].mean(1)
    assert ((n * (cams.centers[0] - c)).sum(1) > 0).float().mean() > 0.999


def test_confidence_quantile_and_errors(views):
    _, cams, res = views
    d = res.depth[:2]
    conf = torch.rand(d.shape, generator=torch.Generator().manual_seed(1)) + 1
    full = mesh_from_depth(d, cams[:2], settings=GridSettings(conf_quantile=0.0))
    half = mesh_from_depth(d, cams[:2], conf, settings=GridSettings(conf_quantile=0.5))
    assert half.vertices.shape[0] < 0.8 * full.vertices.shape[0]
    with pytest.raises(GeometryError, match="all .* pixels are 0"):
        mesh_from_depth(torch.zeros_like(d), cams[:2])
    with pytest.raises(GeometryError, match="confidence threshold"):
        mesh_from_depth(d, cams[:2], conf, settings=GridSettings(min_confidence=5.0))
    with pytest.raises(GeometryError, match="cameras"):
        mesh_from_depth(d, cams[:3])
    with pytest.raises(GeometryError, match="no valid pixel"):
        GeometrySource.oracle(res.rgb[:2], cams[:2], torch.zeros_like(d))
    assert issubclass(GeometryError, ValueError)


@pytest.mark.parametrize("method", ["poisson", "tsdf"])
def test_fuse_and_decimate_to_budget(views, method, capfd):
    _, cams, res = views
    mesh = fuse_depth(res.depth, cams, images=res.rgb, settings=FuseSettings(
        method=method, poisson_depth=7, face_budget=8000, max_points=60_000, threads=1))
    assert "Voxel" not in capfd.readouterr().out  # pymeshlab's C++ progress output is kept off stdout
    assert 4000 < mesh.num_faces <= 8000
    v = mesh.vertices
    # every fused vertex lies near the ground plane or the box surface
    box_d = ((v - torch.tensor([0, 0, 1.0])).abs() - 0.5).clamp_min(0).norm(dim=1)
    box_in = ((v - torch.tensor([0, 0, 1.0])).abs() - 0.5).amax(1).clamp_max(0).abs()
    dist = torch.minimum(v[:, 2].abs(), torch.maximum(box_d, box_in))
    assert dist.quantile(0.95) < 0.05 and dist.max() < 0.3
    with pytest.raises(GeometryError, match="method"):
        fuse_depth(res.depth, cams, settings=FuseSettings(method="marching"))
    small = decimate(mesh, 1000)
    assert small.num_faces <= 1000 and small.vertex_colors is not None


def test_trust_warnings_name_untrained_geometry():
    """Geometry no one should trust is named (collapsed cameras, constant confidence, structureless depth);
    the true geometry of a rendered scene raises none."""
    from distill.data import make_scene
    from distill.geometry import GeometrySource
    from renderers import GLRenderer

    proc = make_scene(1, unlit=True)
    cams = proc.orbit(4, 42, 42)
    res = GLRenderer().render(proc.scene, cams)
    truth = GeometrySource.oracle(res.rgb, cams, res.depth, res.mask)
    assert truth.trust_warnings() == []
    S = 4
    E = torch.eye(3, 4).repeat(S, 1, 1)
    E[1:] = truth.cameras.cam_from_world[1]                  # every view after the first on one pose
    flat = GeometrySource(truth.images, Camera(truth.cameras.K, E, 42, 42), torch.full((S, 42, 42), 2.0),
                          torch.full((S, 42, 42), 1.5), torch.zeros(0), torch.eye(4), "vggt")
    w = " ".join(flat.trust_warnings())
    assert "collapsed" in w and "confidence is nearly constant" in w and "no structure" in w
