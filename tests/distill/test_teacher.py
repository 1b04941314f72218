"""distill.teacher: renders of the baked mesh at target cameras and their validity masks."""
import pytest
import torch

from renderers import GLRenderer, Material, Mesh, Scene

from distill._synthetic import box_over_ground, orbit_cameras
from distill.bake import bake
from distill.geometry import mesh_from_depth
from distill.teacher import TeacherError, TeacherSettings, depth_edges, teacher_render


def _merged(scene) -> Mesh:
    off = scene.meshes[0].vertices.shape[0]
    return Mesh(torch.cat([m.vertices for m in scene.meshes]),
                torch.cat([scene.meshes[0].faces, scene.meshes[1].faces + off]), name="truth")


@pytest.fixture(scope="module")
def baked():
    scene = box_over_ground(texture_size=128)
    # source views all on one side (azimuth 0 to 67.5 degrees): the far side of the box is never seen
    cams = orbit_cameras(16, size=128)[:4]
    res = GLRenderer().render(scene, cams)
    return scene, bake(_merged(scene), res.rgb, cams, size=256)


def test_valid_is_hit_minus_silhouettes_and_depth_edges(baked):
    scene, out = baked
    target = orbit_cameras(2, size=128, start_deg=10.0)
    t = teacher_render(out, target, TeacherSettings(erode_px=2, min_confidence=0.0))
    assert t.rgb.shape == (2, 128, 128, 3) and t.valid.shape == (2, 128, 128)
    assert not (t.valid & ~t.hit).any()
    edges = depth_edges(t.depth, 0.03)
    assert edges.any() and not (t.valid & edges).any()
    # pixels within 2 px of a miss are invalid
    miss = ~t.hit
    near = torch.nn.functional.max_pool2d(miss.float()[:, None], 5, stride=1, padding=2)[:, 0] > 0
    assert not (t.valid & near).any()
    assert t.valid.float().mean() > 0.5 * t.hit.float().mean()
    gt = GLRenderer().render(scene, target)
    confident = teacher_render(out, target)  # default: unseen texels (confidence 0) are invalid too
    assert not (confident.valid & ~t.valid).any()
    def psnr(m):
        return float(-10 * torch.log10(((confident.rgb - gt.rgb) ** 2)[m].mean()))
    # 128² images of a sharp checker: the error left is resampling at checker edges (the bake test measures 256²)
    assert psnr(confident.valid) > 22.0 and psnr(confident.valid) > psnr(t.hit) + 3.0


def test_unseen_surfaces_are_invalid(baked):
    _, out = baked
    # seen from the opposite side (azimuth 225 degrees) much of what is visible was never in a source view
    back = orbit_cameras(16, size=128)[10]
    t = teacher_render(out, back)
    front = teacher_render(out, orbit_cameras(16, size=128)[1])
    assert t.rgb.shape == (128, 128, 3)  # unbatched camera, unbatched result
    assert t.confidence[t.hit].min() < 1e-3
    assert t.valid.float().sum() < 0.9 * t.hit.float().sum()
    assert front.valid.float().sum() > 0.7 * front.hit.float().sum()


def test_confidence_in_the_same_pass_equals_a_second_render(baked):
    """The confidence comes out of the render of the mesh as an extra channel; it is, bit for bit, what the
    former second render gave (the confidence texture on a copy of the mesh, unlit), and so are rgb, depth,
    hit and valid."""
    from distill.teacher import _dilate

    _, out = baked
    target = orbit_cameras(5, size=96, start_deg=100.0)  # partly where no source looked: confidence 0 to 1
    st = TeacherSettings()
    t = teacher_render(out, target, st)
    gl, m = GLRenderer(), out.mesh
    first = gl.render(Scene([m]), target)
    cm = Mesh(m.vertices, m.faces, uv=m.uv, texture=out.confidence[..., None].expand(-1, -1, 3).contiguous(),
              material=Material.unlit())
    conf = gl.render(Scene([cm]), target).rgb[..., 0]
    valid = first.mask & ~_dilate(~first.mask, st.erode_px) & ~_dilate(depth_edges(first.depth, st.depth_edge_ratio),
                                                                         st.erode_px)
    valid &= conf >= st.min_confidence
    assert torch.equal(t.rgb, first.rgb) and torch.equal(t.depth, first.depth) and torch.equal(t.hit, first.mask)
    assert torch.equal(t.confidence, torch.where(first.mask, conf, torch.zeros(())))
    assert torch.equal(t.valid, valid)
    c = t.confidence[t.hit]
    assert c.min() < 1e-3 and c.max() > 0.9  # the fixture spans the range


def test_per_view_meshes_and_errors():
    scene = box_over_ground(texture_size=64)
    cams = orbit_cameras(2, size=64)
    res = GLRenderer().render(scene, cams)
    views = [mesh_from_depth(res.depth[i:i + 1], cams[i], images=res.rgb[i:i + 1]) for i in range(2)]
    t = teacher_render(views, cams)
    assert t.hit.float().mean() > 0.3 and torch.equal(t.confidence[t.hit], torch.ones(int(t.hit.sum())))
    with pytest.raises(TeacherError, match="meshes"):
        teacher_render([], cams)


def test_reprojection_teacher_for_training_batches():
    """train's teacher interface: the batch's own geometry reprojected to its target cameras matches them."""
    from model import encode_pose

    from distill.teacher import ReprojectionTeacher

    scene = box_over_ground(texture_size=64)
    cams = orbit_cameras(8, size=64)
    res = GLRenderer().render(scene, cams)
    src, tgt = [0, 2, 4, 6], [1, 5]
    batch = {"images": res.rgb[src].permute(0, 3, 1, 2)[None], "K": cams.K[src][None],
             "cam_from_world": cams.cam_from_world[src][None], "depth": res.depth[src][None],
             "target_images": res.rgb[tgt].permute(0, 3, 1, 2)[None], "target_K": cams.K[tgt][None],
             "target_cam_from_world": cams.cam_from_world[tgt][None]}
    # a perfect model: pose encoding of the true cameras (principal point at W/2 as VGGT decodes it) and true depth
    K_vggt = cams.K[src].clone()
    K_vggt[:, :2, 2] = 32.0
    out = {"pose_enc": encode_pose(cams.cam_from_world[src], K_vggt, (64, 64))[None],
           "depth": res.depth[src][None, ..., None], "depth_conf": torch.ones(1, 4, 64, 64) * 2}
    for geometry in ("oracle", "predicted"):
        ref = ReprojectionTeacher(geometry)(batch, out)
        assert ref["rgb"].shape == (1, 2, 3, 64, 64) and ref["valid"].shape == (1, 2, 64, 64)
        v = ref["valid"]
        assert v.float().mean() > 0.3
        err = ((ref["rgb"] - batch["target_images"]) ** 2).permute(0, 1, 3, 4, 2)[v].mean()
        # measured: oracle 22.3 dB, predicted 16.3 dB (VGGT's decoded principal point is W/2, half a pixel off
        # the true (W-1)/2, which at 64² on a sharp checker costs that much)
        assert float(-10 * torch.log10(err)) > (20.0 if geometry == "oracle" else 14.0)
        if geometry == "oracle":
            assert torch.allclose(ref["depth"][v], res.depth[tgt][None][v], rtol=0.02)
    empty = dict(out, depth=torch.zeros_like(out["depth"]))
    assert not ReprojectionTeacher("predicted")(batch, empty)["valid"].any()
