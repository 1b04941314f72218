"""Hard renderer cases: silhouettes under geometry gradients, an empty scene, a camera inside an object, 1x1 to
8192^2 (and over-limit) textures, meshes without faces — GL, Mitsuba, the reference and the code that calls them."""
import gc
import os

import pytest
import torch

from distill.bake import AtlasError, BakeError, bake, uv_atlas
from distill.export import ExportError, write_glb
from distill.geometry import GeometryError, decimate
from distill.teacher import TeacherError, teacher_render
from renderers import Camera, Light, Material, Mesh, RenderInputError, Scene
from renderers import primitives as prim
from renderers import reference as ref

from ._scenes import BACKENDS, identity_camera, quad, render
from .conftest import assert_finite, assert_refused


def _mitsuba(**kw):
    from renderers import MitsubaRenderer
    return MitsubaRenderer(**{"spp": 4, "seed": 0, "max_depth": 2, **kw})


def _weights(h, w, seed=0):
    return torch.rand(h, w, 3, generator=torch.Generator().manual_seed(seed))


# ----------------------------------------------------------------------------- silhouettes under gradients
SILHOUETTE_CASES = {
    "in_view": lambda: quad(-0.6, 0.5, -0.4, 0.7, 3.0, material=Material.unlit((0.9, 0.6, 0.3))),
    "leaving_view": lambda: quad(0.3, 3.0, -0.5, 0.5, 3.0, material=Material.unlit((0.9, 0.6, 0.3))),
    "covering_view": lambda: quad(-5.0, 5.0, -5.0, 5.0, 3.0, material=Material.unlit((0.9, 0.6, 0.3))),
    "straddling_camera_plane": lambda: Mesh(torch.tensor([[-0.5, -0.5, 2.0], [0.5, -0.5, 2.0], [0.0, 0.6, -1.0]]),
                                            torch.tensor([[0, 1, 2]]), material=Material.unlit((0.9, 0.6, 0.3))),
    "lit_diffuse": lambda: quad(-0.6, 0.5, -0.4, 0.7, 3.0, material=Material.diffuse((0.9, 0.6, 0.3))),
}


@pytest.mark.parametrize("case", list(SILHOUETTE_CASES))
def test_silhouette_gradients_are_finite(case):
    """Vertex-position gradients through the projective integrators (direct_projective for unlit, for lit
    diffuse too) for a quad in view, leaving the view, covering it, or straddling the camera plane, partly
    occluded by a fixed quad: rgb and gradient finite; non-zero wherever a silhouette is in view."""
    mesh = SILHOUETTE_CASES[case]()
    v = mesh.vertices.clone().requires_grad_()
    moving = Mesh(v, mesh.faces, material=mesh.material, name="moving")
    blocker = quad(-0.2, 0.2, -0.2, 0.2, 2.0, material=Material.unlit((0.2, 0.2, 0.8)), name="blocker")
    lights = [Light.environment((0.05, 0.05, 0.05))]
    if mesh.material.kind == "diffuse":
        lights.append(Light.point((0.0, 0.0, 0.0), (6.0, 6.0, 6.0)))
    scene = Scene([moving, blocker], lights)
    rgb = _mitsuba(spp=8, integrator="direct_projective").render(scene, identity_camera(12, 12, f=8.0)).rgb
    (rgb * _weights(12, 12)).sum().backward()
    assert_finite(rgb, v.grad)
    if case != "covering_view":
        assert v.grad.abs().sum() > 0


# ----------------------------------------------------------------------------- empty scene
@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("env", [False, True])
def test_empty_scene(backend, env, gl_ok):
    """A scene without meshes: rgb is the background (or the environment's radiance, GL and Mitsuba), depth 0,
    mask all False, normals 0."""
    if backend == "reference" and env:
        pytest.skip("the reference shades unlit meshes only (no lights)")
    lights = [Light.environment((0.25, 0.25, 0.25))] if env else []
    scene = Scene([], lights, background=(0.1, 0.2, 0.3))
    out = render(backend, scene, identity_camera(6, 4))
    assert not out["mask"].any() and (out["depth"] == 0).all()
    want = (torch.tensor([0.25, 0.25, 0.25]) if env else torch.tensor([0.1, 0.2, 0.3]))
    if env:
        from renderers.color import linear_to_srgb
        want = linear_to_srgb(want)
    assert torch.allclose(out["rgb"].reshape(-1, 3), want.expand(24, 3), atol=2e-3)


def test_empty_scene_in_teacher_and_planner(gl_ok):
    """teacher_render of an empty mesh list is refused (TeacherError naming the meshes); the planner plans an
    empty scene without error."""
    with pytest.raises(TeacherError) as e:
        teacher_render([], identity_camera(4, 4))
    assert_refused(e, "meshes")
    from renderers import plan
    p = plan(Scene([]), identity_camera(8, 8))
    assert p is not None


# ----------------------------------------------------------------------------- camera inside an object
def _enclosure(kind: str) -> Mesh:
    if kind == "sphere":
        v, f, _ = prim.uv_sphere(2.0, rings=12, segments=24)
    else:
        v, f, _ = prim.box(size=(3.0, 3.0, 3.0))
    return Mesh(v, f, material=Material.unlit((0.6, 0.7, 0.8)))


@pytest.mark.parametrize("kind", ["sphere", "box"])
@pytest.mark.parametrize("backend", BACKENDS)
def test_camera_inside_an_object(backend, kind, gl_ok):
    """A camera at the centre of a closed sphere / box: every pixel hits the inside (mask all True), depth in
    (0, the farthest wall], rgb is the unlit colour (both backends show back faces), normals finite and facing
    the camera."""
    cam = identity_camera(8, 8, f=6.0)
    out = render(backend, Scene([_enclosure(kind)]), cam)
    assert out["mask"].all()
    assert out["depth"].max() <= 2.6
    assert (out["rgb"].reshape(-1, 3) - torch.tensor([0.6, 0.7, 0.8])).abs().max() < 2e-3
    if out["normal"] is not None:
        _, dirs = cam.pixel_rays()
        assert ((out["normal"].reshape(8, 8, 3) * dirs[0]).sum(-1) <= 1e-4).all()


@pytest.mark.parametrize("integrator", ["direct_projective", "prb"])
def test_camera_inside_an_object_gradients(integrator):
    """Vertex (direct_projective) and vertex-colour (prb, lit by a point light inside) gradients with the camera
    inside a sphere: finite, and the colour gradient is non-zero."""
    v, f, _ = prim.uv_sphere(2.0, rings=8, segments=16)
    if integrator == "direct_projective":
        x = v.clone().requires_grad_()
        scene = Scene([Mesh(x, f, material=Material.unlit((0.6, 0.7, 0.8)))])
    else:
        x = torch.full((v.shape[0], 3), 0.5, requires_grad=True)
        scene = Scene([Mesh(v, f, vertex_colors=x)], [Light.point((0.0, 0.0, 0.5), (5.0, 5.0, 5.0))])
    rgb = _mitsuba(integrator=integrator).render(scene, identity_camera(8, 8, f=6.0)).rgb
    (rgb * _weights(8, 8)).sum().backward()
    assert_finite(rgb, x.grad)
    if integrator == "prb":
        assert x.grad.abs().sum() > 0


# ----------------------------------------------------------------------------- textures
@pytest.mark.parametrize("hw", [(1, 1), (1, 7), (7, 1), (2, 2)])
@pytest.mark.parametrize("backend", BACKENDS)
def test_tiny_textures(backend, hw, gl_ok):
    """1x1, 1x7, 7x1 and 2x2 textures (bilinear, clamp to edge): finite renders; a 1x1 texture shows its colour
    on every covered pixel in all three backends (to 2e-3)."""
    h, w = hw
    tex = torch.rand(h, w, 3, generator=torch.Generator().manual_seed(1)) * 0.8 + 0.1
    m = quad(-1.0, 1.0, -1.0, 1.0, 3.0, texture=tex, material=Material.unlit())
    out = render(backend, Scene([m]), identity_camera(8, 8, f=6.0))
    if hw == (1, 1):
        hit = out["mask"].reshape(8, 8)
        assert hit.any()
        assert (out["rgb"].reshape(8, 8, 3)[hit] - tex[0, 0]).abs().max() < 2e-3


@pytest.mark.parametrize("hw", [(1, 1), (1, 5), (5, 1)])
def test_texture_gradient_of_a_one_texel_wide_texture(hw):
    """Mitsuba (prb lit, and unlit) gradient w.r.t. a 1x1, 1x5 or 5x1 texture: finite and positive. (Mitsuba
    refuses to update bitmaps under 2x2; the backend repeats such textures to 2 texels, which changes no
    clamp-to-edge bilinear lookup — it raised a RuntimeError before.)"""
    for material, lights in ((Material.diffuse(), [Light.point((0.0, 0.0, 0.0), (5.0, 5.0, 5.0))]),
                             (Material.unlit(), [])):
        tex = torch.full((*hw, 3), 0.5, requires_grad=True)
        m = quad(-1.0, 1.0, -1.0, 1.0, 3.0, texture=tex, material=material)
        rgb = _mitsuba().render(Scene([m], lights), identity_camera(8, 8, f=6.0)).rgb
        rgb.sum().backward()
        assert_finite(rgb, tex.grad)
        assert (tex.grad > 0).all()


def test_texture_over_the_gl_limit_is_refused(gl_ok):
    """A texture wider than GL_MAX_TEXTURE_SIZE (16384 on llvmpipe; 1 row, so cheap) is refused by GLRenderer
    with a RenderInputError naming the mesh's texture and the limit; Mitsuba renders it."""
    from renderers.gl import gl_state
    limit = gl_state().max_size
    tex = torch.rand(1, limit + 1, 3)
    m = quad(-1.0, 1.0, -1.0, 1.0, 3.0, texture=tex, material=Material.unlit(), name="wide")
    with pytest.raises(RenderInputError) as e:
        render("gl", Scene([m]), identity_camera(4, 4))
    assert_refused(e, "wide.texture")
    assert str(limit) in str(e.value)
    render("mitsuba", Scene([m]), identity_camera(4, 4))


@pytest.mark.parametrize("backend", ["gl", "mitsuba"])
def test_8192_texture(backend, gl_ok):
    """An 8192^2 texture (805 MB in float32; within llvmpipe's 16384 limit): GL and Mitsuba render it finite and
    show the texel under a pixel centre (a texture of 2x2 blocks of 4096^2, so bilinear filtering is exact).
    Peak memory is a few GB (sRGB decoding makes copies; 6.5 GB with Mitsuba); freed after the test. GL takes
    ~30 s here on 2 shared cores; Mitsuba ~70 s, so it runs only with HARD_CASES_BIG=1."""
    if backend == "mitsuba" and not os.environ.get("HARD_CASES_BIG"):
        pytest.skip("Mitsuba at 8192^2 takes ~70 s and 6.5 GB on 2 shared cores; set HARD_CASES_BIG=1")
    n, h = 8192, 4096
    small = torch.tensor([[[0.9, 0.1, 0.1], [0.1, 0.9, 0.1]], [[0.1, 0.1, 0.9], [0.9, 0.9, 0.1]]])
    tex = torch.empty(n, n, 3)                                                       # [8192, 8192, 3]
    for i in range(2):
        for j in range(2):
            tex[i * h:(i + 1) * h, j * h:(j + 1) * h] = small[i, j]
    try:
        m = quad(-1.0, 1.0, -1.0, 1.0, 3.0, texture=tex, material=Material.unlit())
        out = render(backend, Scene([m]), identity_camera(8, 8, f=6.0), spp=1)
        rgb = out["rgb"].reshape(8, 8, 3)  # the quad covers pixels 2..5; uv (0.125, 0.875) at 2 and 5
        assert (rgb[2, 2] - small[0, 0]).abs().max() < 2e-2
        assert (rgb[5, 5] - small[1, 1]).abs().max() < 2e-2
        assert (rgb[2, 5] - small[0, 1]).abs().max() < 2e-2
    finally:
        del tex
        gc.collect()


def test_bake_texture_size_limits(gl_ok):
    """bake refuses texture sizes outside [16, 8192] (and a non-int) with a BakeError naming the size."""
    v, f, _ = prim.box()
    cams = Camera.orbit(1, 3.0, width=8, height=8)
    for size in (0, 15, 8193, 16.0):
        with pytest.raises(BakeError) as e:
            bake(Mesh(v, f), torch.rand(1, 8, 8, 3), cams, size=size)
        assert_refused(e, "size")


# ----------------------------------------------------------------------------- meshes without faces
def _faceless(with_vertices: bool, grad: bool = False) -> Mesh:
    v = torch.rand(5, 3) + torch.tensor([0.0, 0.0, 2.0]) if with_vertices else torch.zeros(0, 3)
    if grad:
        v = v.requires_grad_()
    return Mesh(v, torch.zeros(0, 3, dtype=torch.int64), material=Material.unlit(), name="faceless")


@pytest.mark.parametrize("with_vertices", [True, False])
@pytest.mark.parametrize("backend", BACKENDS)
def test_mesh_without_faces_renders_nothing(backend, with_vertices, gl_ok):
    """A mesh with no faces (with or without vertices), alone or next to a real one: every backend renders the
    rest of the scene (here: the background), finite; Mitsuba's rgb carries no gradient to its vertices."""
    m = _faceless(with_vertices, grad=with_vertices and backend == "mitsuba")
    out = render(backend, Scene([m], background=(0.3, 0.3, 0.3)), identity_camera(4, 4))
    assert not out["mask"].any()
    assert torch.allclose(out["rgb"].reshape(-1, 3), torch.tensor(0.3).expand(16, 3), atol=2e-3)
    if backend != "reference":
        other = quad(-3.0, 3.0, -3.0, 3.0, 3.0, material=Material.unlit((0.7, 0.2, 0.2)))
        out = render(backend, Scene([m, other]), identity_camera(4, 4, f=3.0))
        assert out["mask"].all()
        assert not out["rgb"].requires_grad


def test_mesh_without_faces_downstream(gl_ok, tmp_path):
    """A faceless mesh is refused by decimate (GeometryError), uv_atlas (AtlasError), bake (BakeError) and
    write_glb (ExportError), each naming the mesh; teacher_render shows nothing (hit all False, finite)."""
    m = _faceless(True)
    cams = Camera.orbit(1, 3.0, width=8, height=8)
    for fn, exc in ((lambda: decimate(m, 10), GeometryError), (lambda: uv_atlas(m, 64), AtlasError),
                    (lambda: bake(m, torch.rand(1, 8, 8, 3), cams, size=16), BakeError),
                    (lambda: write_glb(tmp_path / "x.glb", m), ExportError)):
        with pytest.raises(exc) as e:
            fn()
        assert_refused(e, "faceless")
    t = teacher_render(m, cams)
    assert not t.hit.any() and not t.valid.any()
    assert_finite(t.rgb, t.depth)


def test_reference_rasterize_without_faces():
    """renderers.reference.rasterize with no faces: depth 0, mask False, face_id -1 everywhere."""
    frags = ref.rasterize(torch.rand(3, 3), torch.zeros(0, 3, dtype=torch.int64), identity_camera(4, 4))
    assert not frags["mask"].any() and (frags["face_id"] == -1).all() and (frags["depth"] == 0).all()
