"""distill.teacher.reproject: the geometry rendered into target cameras (what the generator is given), checked
against a direct render of the true scene; perturb_geometry: the errors it adds, and only those."""
import math

import pytest
import torch

from distill.data import make_scene
from distill.teacher import Reprojection, TeacherError, perturb_geometry, reproject
from renderers import Camera, GLRenderer, Mesh

SIZE = 64


@pytest.fixture(scope="module")
def scene():
    proc = make_scene(3, unlit=True)
    ring = Camera.orbit(12, 3.4, elevation_deg=30, target=proc.center.tolist(), width=SIZE, height=SIZE)
    src, tgt = ring[[0, 1, 2, 3]], ring[[4, 5]]  # targets 30 and 60 degrees past the last source
    gl = GLRenderer()
    s, t = gl.render(proc.scene, src), gl.render(proc.scene, tgt)
    return proc, src, tgt, s, t


def _inputs(scene, b=1):
    _, src, tgt, s, _ = scene
    images = s.rgb.permute(0, 3, 1, 2)[None].expand(b, -1, -1, -1, -1)
    return (images, s.depth[None].expand(b, -1, -1, -1), src.K[None].expand(b, -1, -1, -1),
            src.cam_from_world[None].expand(b, -1, -1, -1), tgt.K[None].expand(b, -1, -1, -1),
            tgt.cam_from_world[None].expand(b, -1, -1, -1))


def test_reprojection_agrees_with_the_true_render(scene):
    _, _, _, _, truth = scene
    r = reproject(*_inputs(scene))
    assert isinstance(r, Reprojection) and r.rgb.shape == (1, 2, 3, SIZE, SIZE) and r.depth.shape == (1, 2, SIZE, SIZE)
    v = r.valid[0]
    assert not (v & ~r.hit[0]).any()
    assert v.float().sum() > 0.5 * truth.mask.float().sum()          # most of what the targets see is shown
    def psnr(rep):
        err = (rep.rgb[0].permute(0, 2, 3, 1) - truth.rgb) ** 2
        return float(-10 * torch.log10(err[rep.valid[0]].mean()))

    # 64² renders of sharp checkers: what is left is resampling at texel edges (test_teacher measures 128²)
    assert psnr(r) > 21.0
    images, depth, K, E, tK, tE = _inputs(scene)
    E = E.clone()
    E[0, 1:, :, 3] += 0.05                                             # misplaced sources: visibly worse
    assert psnr(reproject(images, depth, K, E, tK, tE)) < psnr(r) - 3.0
    rel = (r.depth[0] - truth.depth).abs() / truth.depth.clamp_min(1e-6)
    assert float(rel[v].median()) < 2e-3 and float(rel[v].quantile(0.95)) < 0.02
    assert torch.equal(r.confidence[0], r.hit[0].float())            # no confidence given: 1 wherever hit
    m = r.model_input()
    assert set(m) == {"rgb", "depth", "valid", "confidence"}


def test_confidence_is_rendered_and_a_sample_without_depth_shows_nothing(scene):
    images, depth, K, E, tK, tE = _inputs(scene, b=2)
    depth = depth.clone()
    depth[1] = 0.0                                                     # sample 1: no geometry at all
    conf = torch.full(depth.shape, 4.0)                                # VGGT's depth_conf: 1 + exp(x)
    r = reproject(images, depth, K, E, tK, tE, conf)
    assert not r.valid[1].any() and not r.hit[1].any()
    c = r.confidence[0][r.valid[0]]
    assert torch.allclose(c, torch.full_like(c, 0.75), atol=2e-3)     # 1 - 1 / conf


def test_confidence_in_the_same_pass_equals_a_second_render(scene):
    """reproject renders the confidence as a per-vertex channel of the depth mesh, in the same pass: what the
    former second render gave (a second depth mesh coloured by the confidence, unlit) to within an ulp, and
    the rest bit for bit as the render of the mesh alone."""
    from distill.geometry import mesh_from_depth
    from distill.teacher import teacher_render

    images, depth, K, E, tK, tE = _inputs(scene)
    conf = 1.0 + 5.0 * torch.rand(depth.shape, generator=torch.Generator().manual_seed(4))
    r = reproject(images, depth, K, E, tK, tE, conf)
    src, tgt = Camera(K[0], E[0], SIZE, SIZE), Camera(tK[0], tE[0], SIZE, SIZE)
    mesh = mesh_from_depth(depth[0], src, conf[0], images[0].permute(0, 2, 3, 1))
    level = (1.0 - 1.0 / conf[0])[..., None].expand(-1, -1, -1, 3).contiguous()
    cm = mesh_from_depth(depth[0], src, conf[0], level)
    alone = teacher_render(mesh, tgt)
    c = torch.where(alone.hit, teacher_render(cm, tgt).rgb[..., 0], torch.zeros(()))
    # a float attribute and one channel of a vec3 one are interpolated by llvmpipe's generated code alike but for
    # rare roundings: measured, 1 pixel of 8192 differed, by one ulp (6e-8); every other pixel bit for bit
    diff = (r.confidence[0] - c).abs()
    assert float(diff.max()) <= 2.4e-7 and int((diff > 0).sum()) <= 0.005 * diff.numel()
    assert float(c[alone.hit].std()) > 0.05
    assert torch.equal(r.rgb[0], alone.rgb.permute(0, 3, 1, 2)) and torch.equal(r.depth[0], alone.depth)
    assert torch.equal(r.hit[0], alone.hit) and torch.equal(r.valid[0], alone.valid)


def test_a_given_mesh_replaces_the_depth_meshes(scene):
    proc, _, tgt, _, _ = scene
    obj = proc.scene.meshes[0]
    mesh = Mesh(obj.vertices, obj.faces, uv=obj.uv, texture=obj.texture, material=obj.material)
    r = reproject(*_inputs(scene), meshes=[mesh])
    direct = GLRenderer().render(type(proc.scene)(meshes=[mesh]), tgt)
    assert torch.equal(r.hit[0], direct.mask)
    assert torch.allclose(r.depth[0], direct.depth)


def test_bad_inputs_are_named(scene):
    images, depth, K, E, tK, tE = _inputs(scene)
    with pytest.raises(TeacherError, match="depth"):
        reproject(images, depth[:, :2], K, E, tK, tE)
    with pytest.raises(TeacherError, match="target_K"):
        reproject(images, depth, K, E, tK[0], tE)


def test_perturb_geometry_errs_as_asked(scene):
    _, src, _, s, _ = scene
    depth, E = s.depth, src.cam_from_world
    torch.manual_seed(0)
    d1, E1 = perturb_geometry(depth, E, scale_error=0.1, depth_noise=0.0, rotation_deg=3.0, translation=0.05,
                              drop_view=0.0)
    torch.manual_seed(0)
    d2, E2 = perturb_geometry(depth, E, scale_error=0.1, depth_noise=0.0, rotation_deg=3.0, translation=0.05,
                              drop_view=0.0)
    assert torch.equal(d1, d2) and torch.equal(E1, E2)                 # seeded
    hit = depth > 0
    ratio = d1[hit] / depth[hit]
    assert float(ratio.std()) < 1e-5 and math.exp(-0.1) - 1e-6 <= float(ratio.mean()) <= math.exp(0.1) + 1e-6
    assert torch.equal(d1[~hit], depth[~hit])
    assert torch.allclose(E1[0], E[0])                                 # the first camera is the world
    R, R1 = E[:, :, :3].double(), E1[:, :, :3].double()
    for i in range(1, len(E)):
        cos = ((R1[i] @ R[i].T).trace() - 1) / 2
        assert math.degrees(math.acos(float(cos.clamp(-1, 1)))) <= 3.0 + 1e-4
        c, c1 = -(R[i].T @ E[i, :, 3].double()), -(R1[i].T @ E1[i, :, 3].double())
        assert float((c1 - c).norm()) <= 0.05 + 1e-5
    torch.manual_seed(1)
    d3, _ = perturb_geometry(depth, E, drop_view=0.999)
    assert (d3[1:] == 0).all() and (d3[0] > 0).any()                   # views dropped, never the first
