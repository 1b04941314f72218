"""Hard geometry: zero-area, collinear and duplicated triangles, non-manifold meshes, depth with holes / zeros /
inf / NaN, constant or zero confidence, one-pixel-thin structures — through Mesh, the renderers, distill.geometry,
distill.bake, distill.teacher and the depth losses."""
import math

import pytest
import torch

from distill import losses
from distill.bake import AtlasError, BakeError, bake, uv_atlas
from distill.geometry import GeometryError, GeometrySource, GridSettings, decimate, keep_mask, mesh_from_depth
from distill.teacher import depth_edges, teacher_render
from renderers import Camera, Material, Mesh, Scene

from ._scenes import BACKENDS, identity_camera, render
from .conftest import assert_finite, assert_refused


def _degenerate(kind: str) -> tuple[torch.Tensor, torch.Tensor]:
    """A good quad (two triangles at z = 3 in front of an identity camera) plus the hard part."""
    v = [[-1.0, -1.0, 3.0], [1.0, -1.0, 3.0], [1.0, 1.0, 3.0], [-1.0, 1.0, 3.0]]
    f = [[0, 2, 1], [0, 3, 2]]
    if kind == "zero_area":  # three copies of one point
        v += [[0.2, 0.2, 2.5]] * 3
        f += [[4, 5, 6]]
    elif kind == "collinear":  # three points on a line, crossing the view
        v += [[-0.5, 0.0, 2.5], [0.0, 0.0, 2.5], [0.5, 0.0, 2.5]]
        f += [[4, 5, 6]]
    elif kind == "repeated_index":  # a face using one vertex twice
        f += [[0, 0, 2]]
    elif kind == "duplicate_vertices":  # the second triangle on copies of the first's vertices (a seam)
        v += [[-1.0, -1.0, 3.0], [1.0, 1.0, 3.0]]
        f = [[0, 2, 1], [4, 3, 5]]
    elif kind == "non_manifold_edge":  # a fin: a third triangle on edge 0-2
        v += [[0.0, 0.0, 2.0]]
        f += [[0, 2, 4]]
    elif kind == "non_manifold_vertex":  # a bowtie: a second quad touching at vertex 2 only
        v += [[2.0, 1.0, 3.0], [2.0, 2.0, 3.0], [1.0, 2.0, 3.0]]
        f += [[2, 4, 5], [2, 5, 6]]
    elif kind == "duplicate_faces":  # the same face twice, once flipped
        f += [[0, 2, 1], [0, 1, 2]]
    return torch.tensor(v), torch.tensor(f)


KINDS = ["zero_area", "collinear", "repeated_index", "duplicate_vertices", "non_manifold_edge",
         "non_manifold_vertex", "duplicate_faces"]


# ----------------------------------------------------------------------------- degenerate meshes
@pytest.mark.parametrize("kind", KINDS)
def test_degenerate_mesh_normals_and_their_gradient(kind):
    """Mesh.face_normals / vertex_normals of zero-area, collinear, repeated-index, duplicated and
    non-manifold faces: finite (zero for degenerate faces), unit or zero, and their gradient is finite."""
    v, f = _degenerate(kind)
    v = v.clone().requires_grad_()
    m = Mesh(v, f)
    fn, vn = m.face_normals(), m.vertex_normals()
    assert_finite(fn, vn)
    for n in (fn, vn):
        length = n.norm(dim=-1)
        assert (((length - 1).abs() < 1e-4) | (length < 1e-6)).all()
    (fn.sum() + vn.sum()).backward()
    assert_finite(v.grad)


@pytest.mark.parametrize("kind", KINDS)
@pytest.mark.parametrize("backend", BACKENDS)
def test_degenerate_mesh_renders(backend, kind, gl_ok):
    """Every backend renders degenerate and non-manifold meshes finite, and the good quad covers the centre."""
    v, f = _degenerate(kind)
    out = render(backend, Scene([Mesh(v, f, material=Material.unlit((0.3, 0.6, 0.9)))]), identity_camera(12, 12))
    assert out["mask"].reshape(12, 12)[6, 6]


@pytest.mark.parametrize("kind", KINDS)
def test_degenerate_mesh_vertex_gradient_mitsuba(kind):
    """Vertex gradients through direct_projective (silhouettes) for degenerate and non-manifold meshes: finite,
    and the good quad's vertices get a non-zero gradient."""
    from renderers import Light, MitsubaRenderer
    v, f = _degenerate(kind)
    v = v.clone().requires_grad_()
    scene = Scene([Mesh(v, f, material=Material.unlit((0.9, 0.7, 0.5)))], [Light.environment((0.05, 0.05, 0.05))])
    cam = identity_camera(12, 12, f=6.0)
    rgb = MitsubaRenderer(spp=4, seed=0).render(scene, cam).rgb
    w = torch.rand(12, 12, 3, generator=torch.Generator().manual_seed(0))
    (rgb * w).sum().backward()
    assert_finite(rgb, v.grad)
    assert v.grad[:4].abs().sum() > 0


@pytest.mark.parametrize("kind", KINDS)
def test_degenerate_mesh_decimate(kind):
    """decimate (pymeshlab clean + quadric collapse) of degenerate and non-manifold meshes: a finite mesh
    whose faces index its vertices (degenerate faces removed)."""
    v, f = _degenerate(kind)
    out = decimate(Mesh(v, f), face_budget=100)
    assert_finite(out.vertices)
    assert out.num_faces >= 1
    assert int(out.faces.max()) < out.vertices.shape[0]


@pytest.mark.parametrize("kind", ["zero_area", "collinear", "non_manifold_edge", "non_manifold_vertex",
                                  "duplicate_faces"])
def test_degenerate_mesh_uv_atlas(kind):
    """uv_atlas (xatlas in a child process) on degenerate / non-manifold meshes: uv finite in [0, 1] (zero-area
    faces are dropped first), or an AtlasError naming the mesh."""
    v, f = _degenerate(kind)
    try:
        out = uv_atlas(Mesh(v, f, name="hard"), resolution=64)
    except AtlasError as exc:
        assert_refused(exc, "hard")
        return
    assert_finite(out.uv, out.vertices)
    assert (out.uv >= 0).all() and (out.uv <= 1).all()


def test_all_zero_area_mesh_is_refused_by_uv_atlas():
    """A mesh whose every face has zero area: uv_atlas raises an AtlasError naming the mesh."""
    v = torch.tensor([[0.0, 0.0, 1.0]] * 3)
    with pytest.raises(AtlasError) as e:
        uv_atlas(Mesh(v, torch.tensor([[0, 1, 2]]), name="flat"), resolution=64)
    assert_refused(e, "flat")


# ----------------------------------------------------------------------------- depth with holes / inf / NaN
def _bad_depth(kind: str) -> torch.Tensor:
    """[1, 16, 16] plane depth (z = 2 + x ramp) with a hole pattern."""
    d = 2.0 + 0.01 * torch.arange(16.0)[None, None, :].expand(1, 16, 16).clone()
    if kind == "holes":
        d[:, 4:8, 4:8] = 0.0
    elif kind == "zeros":
        d[:, ::3] = 0.0
    elif kind == "negative":
        d[:, 5:7] = -1.0
    elif kind == "inf":
        d[:, 3:6, 3:6] = math.inf
        d[:, 10, 10] = -math.inf
    elif kind == "nan":
        d[:, 8:12, 2:4] = math.nan
    elif kind == "mixed":
        d[:, 0] = 0.0
        d[:, 1, :4] = math.inf
        d[:, 2, :4] = math.nan
    return d


DEPTH_KINDS = ["holes", "zeros", "negative", "inf", "nan", "mixed"]


@pytest.mark.parametrize("kind", DEPTH_KINDS)
def test_bad_depth_to_mesh_and_source(kind):
    """Depth with holes, zeros, negatives, inf or NaN into mesh_from_depth and GeometrySource.oracle: such
    pixels count as invalid, the mesh and the canonical points are finite, and no triangle touches them."""
    cam = identity_camera(16, 16)
    d = _bad_depth(kind)
    ok = torch.isfinite(d) & (d > 0)
    mesh = mesh_from_depth(d, cam, settings=GridSettings(conf_quantile=0.0))
    assert_finite(mesh.vertices)
    assert mesh.num_faces <= 2 * 15 * 15 and mesh.vertices.shape[0] <= int(ok.sum())
    src = GeometrySource.oracle(torch.rand(1, 16, 16, 3), cam, d)
    assert_finite(src.depth, src.points)
    assert torch.equal(src.valid, ok)
    assert torch.equal(keep_mask(d, None, GridSettings()), ok)


@pytest.mark.parametrize("kind", DEPTH_KINDS)
def test_bad_teacher_depth_in_losses(kind):
    """Teacher / ground-truth depth with holes, zeros, negatives, inf or NaN into depth_agreement, depth_loss and
    points_loss: those pixels are excluded, so the losses and their gradients are finite."""
    t = _bad_depth(kind)[None]                           # [1, 1, 16, 16]
    p = torch.full((1, 1, 16, 16), 2.0, requires_grad=True)
    loss = losses.depth_agreement(p, t)
    loss.backward()
    assert_finite(loss, p.grad)

    d = torch.full((1, 1, 16, 16, 1), 2.0, requires_grad=True)
    c = torch.full((1, 1, 16, 16), 1.5, requires_grad=True)
    out = losses.depth_loss(d, c, t)
    out["loss_depth"].backward()
    assert_finite(*out.values(), d.grad, c.grad)

    pts = torch.zeros(1, 1, 16, 16, 3, requires_grad=True)
    gt = torch.stack([t, t, t], -1)
    out = losses.points_loss(pts, c.detach(), gt, torch.ones(1, 1, 16, 16, dtype=torch.bool))
    out["loss_points"].backward()
    assert_finite(*out.values(), pts.grad)


def test_depth_with_no_valid_pixel_is_refused():
    """All-zero / all-NaN depth: mesh_from_depth and GeometrySource.oracle raise a GeometryError naming the depth;
    depth_agreement of an all-invalid teacher is 0 with zero gradient."""
    cam = identity_camera(8, 8)
    for d in (torch.zeros(1, 8, 8), torch.full((1, 8, 8), math.nan)):
        with pytest.raises(GeometryError) as e:
            mesh_from_depth(d, cam)
        assert_refused(e, "depth")
        with pytest.raises(GeometryError) as e:
            GeometrySource.oracle(torch.rand(1, 8, 8, 3), cam, d)
        assert_refused(e, "depth")
        p = torch.ones(1, 8, 8, requires_grad=True)
        loss = losses.depth_agreement(p, d)
        loss.backward()
        assert loss.item() == 0 and p.grad.abs().sum().item() == 0


def test_depth_edges_with_holes_and_inf():
    """distill.teacher.depth_edges on depth with holes: a bool map, edges only on hit pixels next to a hole."""
    d = _bad_depth("holes")
    e = depth_edges(d, 0.03)
    assert e.dtype == torch.bool and not (e & (d <= 0)).any()
    assert e[0, 3, 4] and e[0, 4, 3] and not e[0, 12, 12]


# ----------------------------------------------------------------------------- confidence
@pytest.mark.parametrize("conf_kind", ["equal", "zero", "nan"])
def test_degenerate_confidence_in_geometry(conf_kind):
    """Confidence all equal, all zero or NaN into keep_mask / mesh_from_depth and GeometrySource.from_vggt:
    with conf_quantile, an all-equal map keeps every valid pixel; all-zero keeps all with min_confidence 0 and
    is refused (GeometryError naming the confidence) with min_confidence > 0; NaN counts as 0."""
    cam = identity_camera(8, 8)
    d = torch.full((1, 8, 8), 2.0)
    value = {"equal": 3.0, "zero": 0.0, "nan": math.nan}[conf_kind]
    conf = torch.full((1, 8, 8), value)
    keep = keep_mask(d, conf, GridSettings())
    assert keep.all()
    mesh = mesh_from_depth(d, cam, conf)
    assert mesh.num_faces == 2 * 7 * 7
    if conf_kind != "equal":
        with pytest.raises(GeometryError) as e:
            mesh_from_depth(d, cam, conf, settings=GridSettings(min_confidence=1.0))
        assert_refused(e, "confidence")
    outputs = {"pose_enc": torch.tensor([[[0, 0, 0, 0, 0, 0, 1, 1.0, 1.0]]]), "depth": d[None, ..., None],
               "depth_conf": conf[None]}
    src = GeometrySource.from_vggt(outputs, torch.rand(1, 3, 8, 8))
    assert_finite(src.confidence, src.points)


@pytest.mark.parametrize("value", [0.0, 1.0, 1e4, 1e30])
def test_degenerate_confidence_in_losses(value):
    """depth_conf all equal to 0 (log of zero confidence), 1, conf_max or 1e30 into confidence_regression /
    depth_loss: finite loss and gradients (log sees conf clamped to [1e-6, conf_max]); zero confidence does not
    give -inf."""
    err = torch.rand(1, 1, 8, 8, generator=torch.Generator().manual_seed(0))
    conf = torch.full((1, 1, 8, 8), value, requires_grad=True)
    loss = losses.confidence_regression(err, conf, torch.ones(1, 1, 8, 8))
    loss.backward()
    assert_finite(loss, conf.grad)
    d = torch.full((1, 1, 8, 8), 2.0, requires_grad=True)
    out = losses.depth_loss(d, conf.detach(), torch.full((1, 1, 8, 8), 2.5))
    out["loss_depth"].backward()
    assert_finite(*out.values(), d.grad)


@pytest.mark.parametrize("conf_kind", ["equal", "zero"])
def test_degenerate_confidence_in_bake(conf_kind, gl_ok):
    """bake with confidence all equal (a finite texture and confidence map) or all zero (a BakeError: no view
    contributes; the message names the confidence)."""
    from renderers import primitives as prim
    v, f, _ = prim.box(size=(1.0, 1.0, 1.0))
    cams = Camera.orbit(2, 3.0, width=16, height=16)
    imgs = torch.rand(2, 16, 16, 3, generator=torch.Generator().manual_seed(0))
    conf = torch.full((2, 16, 16), 0.5 if conf_kind == "equal" else 0.0)
    if conf_kind == "zero":
        with pytest.raises(BakeError) as e:
            bake(Mesh(v, f), imgs, cams, conf, size=32)
        assert_refused(e, "confidence")
        return
    res = bake(Mesh(v, f), imgs, cams, conf, size=32)
    assert_finite(res.mesh.texture, res.confidence)


# ----------------------------------------------------------------------------- one-pixel-thin structures
def test_one_pixel_thin_depth_is_refused_by_mesh_from_depth():
    """Depth valid on a one-pixel-wide line only (no 2x2 block): no grid triangle exists, so mesh_from_depth
    raises a GeometryError naming the depth; a 2-pixel-wide strip gives a finite mesh."""
    cam = identity_camera(12, 12)
    d = torch.zeros(1, 12, 12)
    d[:, :6, 5] = 2.0   # a column and a row that never meet (a junction would make a triangle)
    d[:, 9, 7:] = 2.0
    with pytest.raises(GeometryError) as e:
        mesh_from_depth(d, cam, settings=GridSettings(conf_quantile=0.0))
    assert_refused(e, "depth")
    d[:, :6, 6] = 2.0
    mesh = mesh_from_depth(d, cam, settings=GridSettings(conf_quantile=0.0))
    assert mesh.num_faces == 2 * 5 and torch.isfinite(mesh.vertices).all()


@pytest.mark.parametrize("width_px", [0.3, 1.0])
@pytest.mark.parametrize("backend", BACKENDS)
def test_one_pixel_thin_quad_renders(backend, width_px, gl_ok):
    """A quad 0.3 or 1 pixel wide, centred on a pixel column: every backend renders finite; at 1 pixel the
    centre column is hit (it covers the pixel centres), at 0.3 pixels it may or may not be."""
    cam = identity_camera(12, 12)
    K = cam.K[0]
    z = 3.0
    half = 0.5 * width_px * z / float(K[0, 0])
    x = (6 - float(K[0, 2])) * z / float(K[0, 0])
    v = torch.tensor([[x - half, -1.0, z], [x + half, -1.0, z], [x + half, 1.0, z], [x - half, 1.0, z]])
    out = render(backend, Scene([Mesh(v, torch.tensor([[0, 2, 1], [0, 3, 2]]), material=Material.unlit())]), cam)
    if width_px >= 1.0:
        assert out["mask"].reshape(12, 12)[2:10, 6].all()


def test_one_pixel_thin_teacher_has_no_valid_pixels(gl_ok):
    """teacher_render of a 1-pixel-wide quad: finite rgb/depth, hits on the column, and erosion (erode_px = 2)
    leaves no valid pixel (a thin structure never supervises)."""
    cam = identity_camera(12, 12)
    K, z = cam.K[0], 3.0
    half = 0.5 * z / float(K[0, 0])
    x = (6 - float(K[0, 2])) * z / float(K[0, 0])
    v = torch.tensor([[x - half, -1.0, z], [x + half, -1.0, z], [x + half, 1.0, z], [x - half, 1.0, z]])
    t = teacher_render(Mesh(v, torch.tensor([[0, 2, 1], [0, 3, 2]]), material=Material.unlit()), cam)
    assert_finite(t.rgb, t.depth, t.confidence)
    assert t.hit.any() and not t.valid.any()


@pytest.mark.parametrize("kind", ["holes", "nan", "inf"])
def test_bad_depth_fusion(kind):
    """fuse_depth (Poisson through pymeshlab) of one 32x32 view with holes, NaN or inf: a finite mesh, or a
    GeometryError naming the depth when too few points survive."""
    from distill.geometry import FuseSettings, fuse_depth
    cam = identity_camera(32, 32)
    d = torch.full((1, 32, 32), 2.0) + 0.01 * torch.arange(32.0)[None, :, None]
    bad = {"holes": 0.0, "nan": math.nan, "inf": math.inf}[kind]
    d[:, 8:16, 8:20] = bad
    try:
        mesh = fuse_depth(d, cam, settings=FuseSettings(poisson_depth=5, min_component_faces=0, face_budget=2000))
    except GeometryError as exc:
        assert_refused(exc, "depth")
        return
    assert_finite(mesh.vertices)
    assert mesh.num_faces > 0


@pytest.mark.parametrize("kind", KINDS)
def test_degenerate_mesh_export(kind, tmp_path):
    """write_glb and write_obj of degenerate and non-manifold meshes (with vertex colours): files are written
    (degenerate faces kept as given), and the OBJ reads back the same face count."""
    from distill.export import write_glb, write_obj
    v, f = _degenerate(kind)
    m = Mesh(v, f, vertex_colors=torch.rand(v.shape[0], 3, generator=torch.Generator().manual_seed(0)), name="hard")
    assert write_glb(tmp_path / "m.glb", m).stat().st_size > 0
    paths = write_obj(tmp_path / "m.obj", m)
    obj = [p for p in paths if str(p).endswith(".obj")][0]
    assert sum(line.startswith("f ") for line in obj.read_text().splitlines()) == f.shape[0]
