"""MitsubaRenderer gradients (dr.wrap) against central finite differences rendered with the same seed: textures
and vertex colours (smooth), vertex positions moving shading only (moving geometry), and silhouettes
(projective integrators). Error: |ad - fd| / max(|fd|, floor) over the gradient vector (as Mitsuba's own tests),
with a threshold per scene kind. Rows go into the gradient-check table (conftest).

Same seed for the primal renders; Mitsuba's adjoint pass draws its own samples (mi.render's seed_grad), so the AD
gradient of a path-traced image is an independent estimate: lit cases need enough spp for the noise (about
1/sqrt(spp) per pixel) to sit well under the threshold. Unlit is point-sampled and exact."""
import pytest
import torch
import torch.nn.functional as F

from renderers import Camera, Light, Material, Mesh, Scene
from renderers.mitsuba_backend import MitsubaRenderer

from .conftest import record_grad

THRESHOLD = {"smooth": 0.05, "moving geometry": 0.10, "silhouettes": 0.15}
FLOOR = 1e-3
W = H = 16
FOCAL = 16.0
Z = 3.0


def _camera() -> Camera:
    K = torch.tensor([[FOCAL, 0.0, (W - 1) / 2], [0.0, FOCAL, (H - 1) / 2], [0.0, 0.0, 1.0]])
    return Camera(K, torch.eye(3, 4), W, H)


def _px(i: float) -> float:
    """World x (or y) at depth Z of pixel column (row) i."""
    return (i - (W - 1) / 2) / FOCAL * Z


def _quad(x0, x1, y0, y1, z=Z):
    v = torch.tensor([[x0, y0, z], [x1, y0, z], [x1, y1, z], [x0, y1, z]])
    return v, torch.tensor([[0, 2, 1], [0, 3, 2]]), torch.tensor([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]])


def _weights(seed=0):
    """Smooth random per-pixel weights plus a ramp, so every parameter moves the loss."""
    g = torch.Generator().manual_seed(seed)
    small = torch.rand(1, 3, 3, 3, generator=g)
    w = F.interpolate(small, size=(H, W), mode="bilinear", align_corners=False)[0].permute(1, 2, 0)
    ramp = torch.linspace(0.0, 1.0, W)
    return 0.5 * w + ramp[None, :, None] + ramp[:, None, None]


def _loss(renderer, scene_fn, x, w) -> torch.Tensor:
    return (renderer.render(scene_fn(x), _camera()).rgb * w).sum()


def _compare(name, kind, renderer_ad, renderer_fd, scene_fn, x0, h, method, seed=0):
    """AD gradient of sum(rgb * w) against central differences along every coordinate (same seed)."""
    w = _weights(seed)
    x = x0.detach().clone().requires_grad_()
    loss = _loss(renderer_ad, scene_fn, x, w)
    loss.backward()
    ad = x.grad.reshape(-1).double()
    fd = torch.zeros_like(ad)
    flat = x0.detach().reshape(-1)
    with torch.no_grad():
        for k in range(flat.numel()):
            p, m = flat.clone(), flat.clone()
            p[k] += h
            m[k] -= h
            fd[k] = (float(_loss(renderer_fd, scene_fn, p.reshape(x0.shape), w))
                     - float(_loss(renderer_fd, scene_fn, m.reshape(x0.shape), w))) / (2 * h)
    assert torch.isfinite(ad).all() and torch.isfinite(fd).all()
    rel = float((ad - fd).norm() / fd.norm().clamp_min(FLOOR))
    cos = float(F.cosine_similarity(ad, fd, dim=0))
    record_grad(name, kind, method, rel, THRESHOLD[kind], f"cos {cos:.4f}, |fd| {float(fd.norm()):.3g}")
    assert rel < THRESHOLD[kind], f"{name}: rel err {rel:.3f} (ad {ad.tolist()}, fd {fd.tolist()})"
    return rel


def _lights():
    return [Light.point((0.5, -0.5, 0.0), (8.0, 8.0, 8.0)), Light.environment((0.05, 0.05, 0.05))]


# ----------------------------------------------------------------------------- smooth: colours
@pytest.mark.parametrize("integrator", ["prb", "unlit"])
def test_texture_gradient(integrator):
    """A 2x2 texture on a quad filling the view; prb (lit diffuse) or unlit (point-sampled, linear in the
    texture): AD vs central differences (h = 1e-2) within the smooth threshold."""
    v, f, uv = _quad(-3.0, 3.0, -3.0, 3.0)
    material = Material.diffuse() if integrator == "prb" else Material.unlit()
    lights = _lights() if integrator == "prb" else []
    scene_fn = lambda t: Scene([Mesh(v, f, uv=uv, texture=t, material=material)], lights)
    tex = torch.tensor([[[0.2, 0.5, 0.8], [0.7, 0.3, 0.4]], [[0.5, 0.5, 0.2], [0.3, 0.8, 0.6]]])
    r = MitsubaRenderer(spp=16 if integrator == "unlit" else 256, max_depth=2, seed=3, integrator=integrator)
    _compare(f"mitsuba texture 2x2 ({integrator})", "smooth", r, r, scene_fn, tex, 1e-2, f"{integrator}, same seed")


@pytest.mark.parametrize("integrator", ["prb", "unlit"])
def test_vertex_color_gradient(integrator):
    """Vertex colours of a quad filling the view; prb (lit) or unlit: AD vs central differences (h = 1e-2)."""
    v, f, _ = _quad(-3.0, 3.0, -3.0, 3.0)
    material = Material.diffuse() if integrator == "prb" else Material.unlit()
    lights = _lights() if integrator == "prb" else []
    scene_fn = lambda c: Scene([Mesh(v, f, vertex_colors=c, material=material)], lights)
    col = torch.tensor([[0.2, 0.5, 0.8], [0.7, 0.3, 0.4], [0.5, 0.5, 0.2], [0.3, 0.8, 0.6]])
    r = MitsubaRenderer(spp=16 if integrator == "unlit" else 256, max_depth=2, seed=4, integrator=integrator)
    _compare(f"mitsuba vertex colours ({integrator})", "smooth", r, r, scene_fn, col, 1e-2, f"{integrator}, same seed")


# ----------------------------------------------------------------------------- moving geometry (shading only)
@pytest.mark.parametrize("integrator", ["prb", "direct_projective"])
def test_vertex_motion_in_depth_gradient(integrator):
    """A lit diffuse quad filling the view moved along z and tilted (two parameters): only shading changes
    (no silhouette in view). prb and direct_projective vs central differences (h = 1e-2)."""
    v0, f, _ = _quad(-4.0, 4.0, -4.0, 4.0)

    def scene_fn(p):  # p = (dz, tilt): z += dz + tilt * y
        dz = p[0] + p[1] * v0[:, 1]
        return Scene([Mesh(v0 + torch.stack([torch.zeros(4), torch.zeros(4), dz], 1), f,
                           material=Material.diffuse((0.8, 0.7, 0.6)))], _lights())

    r = MitsubaRenderer(spp=32, max_depth=2, seed=5, integrator=integrator)
    _compare(f"mitsuba vertices dz+tilt ({integrator})", "moving geometry", r, r, scene_fn, torch.zeros(2), 1e-2,
             f"{integrator}, same seed")


# ----------------------------------------------------------------------------- silhouettes
@pytest.mark.parametrize("material", ["unlit", "diffuse"])
def test_vertex_translation_silhouette_gradient(material):
    """A quad translated in x and y in front of a dim environment: the change is (nearly) all silhouette.
    Edges on pixel centres and an FD step of 0.15 px, so no edge crosses a pixel boundary. direct_projective
    (AD spp 128 unlit / 1024 lit) vs central differences of the same integrator (spp 1024 / 2048, same seed)."""
    v0, f, _ = _quad(_px(3), _px(11), _px(4), _px(12))
    mat = Material.unlit((0.9, 0.8, 0.7)) if material == "unlit" else Material.diffuse((0.9, 0.8, 0.7))
    lights = [Light.environment((0.05, 0.05, 0.05))]
    if material == "diffuse":
        lights.append(Light.point((0.0, 0.0, 0.0), (8.0, 8.0, 8.0)))
    scene_fn = lambda t: Scene([Mesh(v0 + torch.cat([t, torch.zeros(1)]), f, material=mat)], lights)
    ad = MitsubaRenderer(spp=128 if material == "unlit" else 1024, seed=1, max_depth=2, integrator="direct_projective")
    fd = MitsubaRenderer(spp=1024 if material == "unlit" else 2048, seed=1, max_depth=2, integrator="direct_projective")
    _compare(f"mitsuba vertices x,y silhouette ({material})", "silhouettes", ad, fd, scene_fn, torch.zeros(2),
             0.15 * Z / FOCAL, "direct_projective, same seed")
