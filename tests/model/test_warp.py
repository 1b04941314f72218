"""model.warp: backward warping by a target depth map, checked against GL renders, finite differences and
identities; and VGGTNVS's blend of warped source pixels (config nvs_warp)."""
import pytest
import torch
import torch.nn.functional as F

from model.nvs import VGGTNVS
from model.warp import FEATURES, warp_sources


def _views(n_views=16, pick=(0, 2), size=256, with_box=True):
    from renderers import GLRenderer, Scene

    from distill._synthetic import box_over_ground, orbit_cameras

    scene = box_over_ground(texture_size=256)
    if not with_box:
        scene = Scene(meshes=[scene.meshes[0]], background=scene.background)
    cams = orbit_cameras(n_views, size=size)[list(pick)]
    res = GLRenderer(supersample=3).render(scene, cams)
    return cams, res


@pytest.fixture(scope="module")
def two_views():
    return _views()


def test_target_equal_to_a_source_gives_back_its_image():
    g = torch.Generator().manual_seed(0)
    images = torch.rand(1, 2, 3, 20, 24, generator=g)
    K = torch.tensor([[20.0, 0, 11.5], [0, 20.0, 9.5], [0, 0, 1]]).expand(1, 2, 3, 3)
    E = torch.eye(3, 4).repeat(1, 2, 1, 1)
    E[0, 1, 0, 3] = 0.3
    depth = 1.0 + torch.rand(1, 2, 20, 24, generator=g)
    res = warp_sources(images, K, E, K[:, :1], E[:, :1], depth[:, :1], depth)
    assert torch.allclose(res.colour[0, 0, 0], images[0, 0], atol=1e-5)
    assert res.usable[0, 0, 0].all()
    assert res.agreement[0, 0, 0].abs().max() < 1e-4
    assert res.features().shape == (1, 1, 2, FEATURES, 20, 24)


def test_warp_agrees_with_gl_renders_and_flags_occlusion(two_views):
    """View A warped into view B by B's depth reproduces B's render where A sees the same point; ground that the
    box hides from A (found from a render of A without the box) is flagged as occluded."""
    from distill.teacher import _dilate, depth_edges

    cams, res = two_views
    images = res.rgb.permute(0, 3, 1, 2)[None]                                # [1, 2, 3, H, W]
    K, E = cams.K[None], cams.cam_from_world[None]
    a, b = slice(0, 1), slice(1, 2)
    w = warp_sources(images[:, a], K[:, a], E[:, a], K[:, b], E[:, b], res.depth[None, b], res.depth[None, a])
    hit_b = res.depth[1] > 0
    calm = hit_b & ~_dilate(depth_edges(res.depth[1:2], 0.03), 2)[0]
    seen = w.usable[0, 0, 0] & (w.agreement[0, 0, 0].abs() < 0.5) & calm
    assert seen.float().mean() > 0.4
    diff = (w.colour[0, 0, 0] - images[0, 1])[:, seen]
    # exact geometry: the typical pixel matches to rounding; bilinear resampling of the checkers' edges is the rest
    assert diff.abs().mean(0).median() < 1e-4
    psnr = -10 * torch.log10(diff.pow(2).mean())
    assert psnr > 28, f"warped A vs B on pixels A sees: {psnr:.1f} dB"

    # occlusion truth from renderers alone: B's ground points (a render without the box) projected into A by
    # renderers.Camera.project; hidden where A's full render is much nearer there than A's ground-only render
    from model import depth_to_world_points

    _, ground = _views(with_box=False)
    pts = depth_to_world_points(ground.depth[1], cams.K[1], cams.cam_from_world[1]).reshape(-1, 3)
    uv, za = cams[0:1].project(pts)
    px = uv[0].round().long()
    size = ground.depth.shape[-1]
    inside = (za[0] > 0) & (px >= 2).all(-1) & (px < size - 2).all(-1) & (ground.depth[1].reshape(-1) > 0)
    px = px.clamp(0, size - 1)
    full_a, ground_a = res.depth[0][px[:, 1], px[:, 0]], ground.depth[0][px[:, 1], px[:, 0]]
    box_a = (res.depth[0] > 0) & (res.depth[0] < ground.depth[0] - 0.05)       # A's pixels showing the box
    near_edge = _dilate(box_a[None] ^ F.max_pool2d(box_a[None, None].float(), 3, 1, 1)[0].bool(), 3)[0]
    calm_b = ~_dilate(depth_edges(ground.depth[1:2], 0.03), 2)[0].reshape(-1)
    calm_b &= ~near_edge[px[:, 1], px[:, 0]]
    hidden = (inside & calm_b & (full_a < ground_a - 0.05)).reshape(ground.depth[1].shape)
    visible = (inside & calm_b & ((full_a - ground_a).abs() < 1e-3)).reshape(ground.depth[1].shape)
    assert hidden.sum() > 50 and visible.sum() > 1000

    w_ground = warp_sources(images[:, a], K[:, a], E[:, a], K[:, b], E[:, b], ground.depth[None, b],
                            res.depth[None, a])
    nearer = w_ground.agreement[0, 0, 0] < -0.5
    assert nearer[hidden].float().mean() > 0.95, "ground the box hides from A is flagged occluded"
    assert nearer[visible].float().mean() < 0.01, "ground A sees is not"


def test_gradients_match_finite_differences():
    g = torch.Generator().manual_seed(1)
    h, w = 6, 7
    yy, xx = torch.meshgrid(torch.linspace(0, 1, h), torch.linspace(0, 1, w), indexing="ij")
    images = torch.stack([torch.stack((torch.sin(3 * xx + k), torch.cos(2 * yy - k), xx * yy))
                          for k in range(2)])[None].double()                   # smooth: bilinear is C1 almost
    K = torch.tensor([[6.0, 0, 3.0], [0, 6.0, 2.5], [0, 0, 1]], dtype=torch.float64).expand(1, 2, 3, 3)
    E = torch.eye(3, 4, dtype=torch.float64).repeat(1, 2, 1, 1)
    E[0, 1, 0, 3] = 0.05
    tE = torch.eye(3, 4, dtype=torch.float64)[None, None].clone()
    tE[0, 0, 0, 3] = 0.02
    depth = (2.0 + 0.3 * torch.rand(1, 1, h, w, generator=g, dtype=torch.float64)).requires_grad_()
    src_depth = (2.0 + 0.3 * torch.rand(1, 2, h, w, generator=g, dtype=torch.float64)).requires_grad_()

    def f(d, sd):
        r = warp_sources(images, K, E, K[:, :1], tE, d, sd, tolerance=0.5)
        inner = (slice(None),) * 3 + (slice(None), slice(1, -1), slice(1, -1))
        return r.colour[inner], r.agreement[..., 1:-1, 1:-1]

    assert torch.autograd.gradcheck(f, (depth, src_depth), eps=1e-6, atol=1e-5)


def test_shapes_and_tolerance_are_checked():
    images = torch.rand(1, 2, 3, 8, 8)
    K = torch.eye(3).expand(1, 2, 3, 3)
    E = torch.eye(3, 4).expand(1, 2, 3, 4)
    with pytest.raises(ValueError, match="target_depth"):
        warp_sources(images, K, E, K[:, :1], E[:, :1], torch.ones(1, 2, 8, 8))
    with pytest.raises(ValueError, match="tolerance"):
        warp_sources(images, K, E, K[:, :1], E[:, :1], torch.ones(1, 1, 8, 8), tolerance=0.0)


# ------------------------------------------------------------------------------------ VGGTNVS with nvs_warp

def _warp_model(seed=0):
    torch.manual_seed(seed)
    return VGGTNVS("tiny", enable_track=False, gradient_checkpointing=False, nvs_warp=True)


def _cams(b, n, h, w):
    K = torch.tensor([[30.0, 0, (w - 1) / 2], [0, 30.0, (h - 1) / 2], [0, 0, 1]]).expand(b, n, 3, 3)
    return K, torch.eye(3, 4).expand(b, n, 3, 4)


def test_blend_uses_sources_where_its_camera_says_so():
    """All sources at the target's camera: every depth maps a pixel onto itself, so with the generated
    candidate switched off the output is the mean of the source images (the blend starts uniform)."""
    model = _warp_model().eval()
    g = torch.Generator().manual_seed(3)
    images = torch.rand(1, 3, 3, 28, 28, generator=g)
    cams = _cams(1, 3, 28, 28)
    with torch.no_grad():
        model.nvs.blend_generated.bias.fill_(-30.0)
        out = model(images, target_cameras=(cams[0][:, :2], cams[1][:, :2]), source_cameras=cams)
    assert out["rgb"].shape == (1, 2, 3, 28, 28)
    assert torch.allclose(out["rgb"][0, 0], images[0].mean(0), atol=1e-4)
    assert out["source_weight"].min() > 0.999
    with torch.no_grad():
        model.nvs.blend_generated.bias.fill_(30.0)
        out = model(images, target_cameras=(cams[0][:, :1], cams[1][:, :1]), source_cameras=cams)
    assert torch.allclose(out["rgb"], out["rgb_generated"], atol=1e-6)


def test_warp_model_needs_cameras_and_loads_plain_nvs_weights():
    model = _warp_model()
    images = torch.rand(1, 2, 3, 28, 28)
    K, E = _cams(1, 1, 28, 28)
    from model.nvs import target_rays
    with pytest.raises(ValueError, match="target_cameras"):
        model(images, target_rays(K, E, 28, 28))
    with pytest.raises(ValueError, match="source_cameras"):
        model(images, target_cameras=(K, E), source_cameras=(K, E))       # 1 camera for 2 sources
    # predicted source cameras: the camera head runs, gradients reach the depth head and the blend
    out = model(images, target_cameras=(K, E), heads={"rgb"})
    out["rgb"].square().mean().backward()
    assert model.nvs.blend[-1].weight.grad is not None
    torch.manual_seed(5)
    plain = VGGTNVS("tiny", enable_track=False)
    missing, _ = model.load_state_dict(plain.state_dict())
    assert sorted(missing) == sorted(k for k in model.state_dict() if k.startswith("nvs.blend"))
    assert torch.equal(model.nvs.rgb_out[0].weight, plain.nvs.rgb_out[0].weight)


def test_depth_scale_search_recovers_a_wrong_scale():
    """Depths 12 % too large (target and sources alike): the factor that makes two sources agree about the
    target's pixels undoes it to within half a percent."""
    from model.warp import fit_depth_scale

    cams, res = _views(pick=(0, 2, 1), size=128)
    images = res.rgb.permute(0, 3, 1, 2)[None]
    K, E = cams.K[None], cams.cam_from_world[None]
    src, tgt = slice(0, 2), slice(2, 3)
    depth = res.depth[None] * 1.12
    s = fit_depth_scale(images[:, src], K[:, src], E[:, src], K[:, tgt], E[:, tgt], depth[:, tgt], depth[:, src])
    assert s.shape == (1,)
    assert abs(float(s[0]) * 1.12 - 1.0) < 5e-3, float(s[0])
    s = fit_depth_scale(images[:, src], K[:, src], E[:, src], K[:, tgt], E[:, tgt], res.depth[None, tgt],
                        res.depth[None, src])
    assert abs(float(s[0]) - 1.0) < 5e-3
