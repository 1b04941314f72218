"""VGGTNVS with nvs_condition="reprojection": old checkpoints load and behave as before, the reprojection reaches
the target tokens and the warp, the depth scale comes from the reprojection, and one source view works."""
import math

import pytest
import torch

from model.nvs import VGGTNVS
from model.warp import fit_depth_scale

H = W = 28


def _cams(b=1, t=2):
    K = torch.tensor([[30.0, 0, (W - 1) / 2], [0, 30.0, (H - 1) / 2], [0, 0, 1]]).expand(b, t, 3, 3).clone()
    angle = torch.linspace(0.05, 0.3, t)
    R = torch.stack([torch.tensor([[c, 0, s_], [0, 1, 0], [-s_, 0, c]]) for c, s_ in zip(angle.cos(), angle.sin())])
    E = torch.cat((R, torch.tensor([0.1, 0.0, 0.0]).expand(t, 3)[..., None]), dim=-1).expand(b, t, 3, 4).clone()
    return K, E


def _sources(b=1, s=2):
    """Source cameras near the targets (the first is the world), so that their pixels are usable by the warp."""
    K, _ = _cams(b, s)
    E = torch.eye(3, 4).expand(b, s, 3, 4).clone()
    E[:, 1:, 0, 3] = 0.05
    return K, E


def _reprojection(b=1, t=2, seed=0, share=0.6):
    g = torch.Generator().manual_seed(seed)
    return {"rgb": torch.rand(b, t, 3, H, W, generator=g), "depth": 1.0 + torch.rand(b, t, H, W, generator=g),
            "valid": torch.rand(b, t, H, W, generator=g) < share,
            "confidence": torch.rand(b, t, H, W, generator=g)}


@pytest.fixture(scope="module")
def pair():
    torch.manual_seed(0)
    rays_model = VGGTNVS("tiny", enable_track=False, gradient_checkpointing=False, nvs_warp=True)
    for p in rays_model.nvs.parameters():  # a "trained" blend: non-zero everywhere
        torch.nn.init.normal_(p, std=0.05)
    cond = VGGTNVS(rays_model.config.replace(nvs_condition="reprojection"))
    missing, unexpected = cond.load_state_dict(rays_model.state_dict())
    assert not unexpected and all(k.startswith("nvs.reprojection_embed.") for k in missing)
    return rays_model.eval(), cond.eval()


def test_rays_checkpoint_behaves_as_before(pair):
    old, new = pair
    images = torch.rand(1, 2, 3, H, W, generator=torch.Generator().manual_seed(1))
    K, E = _cams()
    with torch.no_grad():
        a = old(images, target_cameras=(K, E), source_cameras=_sources())
        b = new(images, target_cameras=(K, E), source_cameras=_sources())     # nothing reprojected
        c = new(images, target_cameras=(K, E), source_cameras=_sources(), target_reprojection=_reprojection())
    for k in ("rgb", "rgb_generated", "target_depth", "source_weight", "depth"):
        torch.testing.assert_close(b[k], a[k], atol=1e-6, rtol=0)
    # a reprojection changes nothing before the blend (its embedding starts at zero) ...
    for k in ("rgb_generated", "target_depth", "depth"):
        torch.testing.assert_close(c[k], a[k], atol=1e-6, rtol=0)
    # ... and the blend through the depth the warp takes from it
    assert (c["rgb"] - a["rgb"]).abs().max() > 1e-3


def test_no_targets_is_vggt(pair):
    old, new = pair
    images = torch.rand(1, 3, 3, H, W, generator=torch.Generator().manual_seed(2))
    with torch.no_grad():
        a, b = old(images), new(images)
    for k in ("pose_enc", "depth", "depth_conf", "world_points"):
        assert torch.equal(a[k], b[k])


def test_reprojection_reaches_tokens_and_gets_gradients(pair):
    _, new = pair
    model = VGGTNVS(new.config)
    model.load_state_dict(new.state_dict())
    model.train()
    images = torch.rand(1, 2, 3, H, W, generator=torch.Generator().manual_seed(3))
    K, E = _cams()
    out = model(images, target_cameras=(K, E), source_cameras=_sources(), target_reprojection=_reprojection())
    out["rgb"].mean().backward()
    g = model.nvs.reprojection_embed.weight.grad
    assert g is not None and g.abs().sum() > 0
    extra = model.nvs.blend[0].weight.grad[:, -2:]                            # validity, depth disagreement
    assert extra.abs().sum() > 0
    with torch.no_grad():  # once the embedding is non-zero, the generated colour depends on the reprojection
        model.nvs.reprojection_embed.weight.normal_(std=0.05)
        model.eval()
        a = model(images, target_cameras=(K, E), target_reprojection=_reprojection(seed=0))
        b = model(images, target_cameras=(K, E), target_reprojection=_reprojection(seed=1))
    assert (a["rgb_generated"] - b["rgb_generated"]).abs().max() > 1e-4


def test_depth_scale_from_the_reprojection(pair):
    _, new = pair
    depth = 0.5 + torch.rand(2, 2, H, W, generator=torch.Generator().manual_seed(4))
    rep = {"depth": depth * torch.tensor([1.1, 0.95]).view(2, 1, 1, 1), "valid": torch.ones(2, 2, H, W, dtype=torch.bool)}
    rep["valid"][1] = False
    rep["valid"][1, 0, 0, :3] = True                                          # under 1 % of the pixels: no verdict
    s = new._scale_from_reprojection(depth, rep)
    assert abs(float(s[0]) - 1.1) < 1e-5 and math.isnan(float(s[1]))


def test_bad_reprojection_is_named(pair):
    _, new = pair
    images = torch.rand(1, 2, 3, H, W)
    K, E = _cams()
    bad = _reprojection()
    bad["depth"] = bad["depth"][:, :1]
    with pytest.raises(ValueError, match="target_reprojection\\['depth'\\]"):
        new(images, target_cameras=(K, E), target_reprojection=bad)
    with pytest.raises(ValueError, match="target_reprojection must be a dict"):
        new(images, target_cameras=(K, E), target_reprojection=torch.zeros(1))


def test_one_source_view(pair):
    _, new = pair
    images = torch.rand(1, 1, 3, H, W, generator=torch.Generator().manual_seed(5))
    K, E = _cams()
    rep = _reprojection()
    rep["depth"] = torch.full((1, 2, H, W), float("nan"))                  # nothing usable: the search decides
    rep["valid"] = torch.zeros(1, 2, H, W, dtype=torch.bool)
    with torch.no_grad():
        out = new(images, target_cameras=(K, E), target_reprojection=rep)
    assert out["rgb"].shape == (1, 2, 3, H, W) and torch.isfinite(out["rgb"]).all()
    # one source: no two sources to compare, so the scale search keeps 1
    assert torch.equal(out["warp_depth_scale"], torch.ones(1))


def test_scale_search_without_two_sources_keeps_one():
    images = torch.rand(1, 1, 3, H, W)
    K, E = _cams(t=1)
    Ks = K.clone()
    Es = torch.eye(3, 4).expand(1, 1, 3, 4).clone()
    s = fit_depth_scale(images, Ks, Es, K, E, torch.ones(1, 1, H, W), torch.ones(1, 1, H, W))
    assert torch.equal(s, torch.ones(1))


def test_given_source_depth_decides_visibility(pair):
    _, new = pair
    images = torch.rand(1, 2, 3, H, W, generator=torch.Generator().manual_seed(6))
    K, E = _cams()
    kw = dict(target_cameras=(K, E), source_cameras=_sources(), target_reprojection=_reprojection())
    with torch.no_grad():
        own = new(images, **kw)
        zero = new(images, **kw, source_depth=torch.zeros(1, 2, H, W))       # 0 = unknown: the model's own
        near = new(images, **kw, source_depth=torch.full((1, 2, H, W), 0.2))  # every source sees an occluder
    assert torch.equal(own["rgb"], zero["rgb"])
    assert (own["rgb"] - near["rgb"]).abs().max() > 1e-3
    with pytest.raises(ValueError, match="source_depth"):
        new(images, **kw, source_depth=torch.zeros(1, 1, H, W))
