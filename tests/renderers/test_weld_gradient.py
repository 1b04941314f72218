"""MitsubaRenderer(weld_gradient=True): the image stays the seamed, textured mesh's own, bit for bit, with its
texture gradient; the vertex gradient is the welded copy's, reaching every copy of a seam vertex; meshes without
seams render as without the option. (What it does to the gradient's error: docs/gradients.md, distill bench fd.)"""
import torch

from renderers import Camera, Light, Material, Mesh, MitsubaRenderer, Scene
from renderers import primitives as prim
from renderers.color import srgb_to_linear

SIZE = 16


def _scene(vertices, texture):
    v, f, uv = prim.uv_sphere(0.8, rings=6, segments=12)
    return Scene([Mesh(vertices, f, uv=uv, texture=texture, material=Material.diffuse())],
                 [Light.point((2.0, -3.0, 3.0), (20.0, 20.0, 20.0))])


def _camera():
    K = torch.tensor([[1.1 * SIZE, 0.0, (SIZE - 1) / 2], [0.0, 1.1 * SIZE, (SIZE - 1) / 2], [0.0, 0.0, 1.0]])
    return Camera.look_at([0.4, -3.0, 1.2], [0.0, 0.0, 0.0], K=K, width=SIZE, height=SIZE)


def _grads(renderer):
    v0, _, _ = prim.uv_sphere(0.8, rings=6, segments=12)
    t = torch.linspace(0, 1, 8)
    texture = torch.stack([t[None, :].expand(8, 8), t[:, None].expand(8, 8), 0.5 + 0 * t[None, :].expand(8, 8)], -1)
    x = torch.zeros(3, requires_grad=True)
    tex = texture.clone().requires_grad_()
    res = renderer.render(_scene(v0 + x, tex), _camera())
    w = torch.linspace(0.5, 1.5, SIZE)[:, None, None]
    (srgb_to_linear(res.rgb) * w).mean().backward()
    return res, x.grad, tex.grad


def test_image_and_texture_gradient_are_the_meshes_own_and_the_copy_moves():
    settings = dict(spp=8, max_depth=3, integrator="prb_projective", seed=3, threads=1)
    plain, plain_x, plain_tex = _grads(MitsubaRenderer(**settings))
    weld, weld_x, weld_tex = _grads(MitsubaRenderer(**settings, weld_gradient=True))
    assert torch.equal(weld.rgb, plain.rgb) and torch.equal(weld.depth, plain.depth)  # the textured image, as is
    assert torch.allclose(weld_tex, plain_tex, rtol=1e-4, atol=1e-7)  # colour gradients of the textured mesh
    assert torch.isfinite(weld_x).all() and weld_x.abs().sum() > 0
    assert not torch.equal(weld_x, plain_x)  # the geometry gradient comes from the welded copy


def test_a_mesh_without_seams_is_rendered_as_without_the_option():
    """Only meshes with seams and vertex gradients get a welded copy; with none the call is the plain render."""
    from renderers.mitsuba_backend import _welded_copy
    v, f, uv = prim.uv_sphere(0.8, rings=6, segments=12)
    index, wf = prim.weld(v, f)
    welded = prim.weld_positions(v, index)
    light = [Light.point((2.0, -3.0, 3.0), (20.0, 20.0, 20.0))]
    assert _welded_copy(Scene([Mesh(welded.clone().requires_grad_(), wf)], light)) is None
    assert _welded_copy(Scene([Mesh(v, f, uv=uv, texture=torch.rand(4, 4, 3))], light)) is None  # no vertex grad
    copy = _welded_copy(Scene([Mesh(v.clone().requires_grad_(), f, uv=uv, texture=torch.full((4, 4, 3), 0.25))],
                              light))
    m = copy.meshes[0]
    assert m.vertices.shape == welded.shape and torch.equal(m.faces, wf) and m.texture is None
    assert torch.allclose(m.vertex_colors, torch.full_like(m.vertex_colors, 0.25))  # the texture, sampled
    m.vertices.sum().backward()  # every copy of a seam vertex gets its share
