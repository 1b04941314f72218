"""model.nvs.VGGTNVS: shapes, strict loading of VGGT weights into the shared part, gradients, freezing."""
import pytest
import torch

from model import VGGT
from model.nvs import VGGTNVS, target_rays
from model.weights import WeightsError

H = W = 28


def _tiny(cls, seed=0):
    torch.manual_seed(seed)
    return cls("tiny", enable_track=False, gradient_checkpointing=False)


def _inputs(b=1, s=2, t=2, seed=0):
    g = torch.Generator().manual_seed(seed)
    images = torch.rand(b, s, 3, H, W, generator=g)
    K = torch.tensor([[30.0, 0, (W - 1) / 2], [0, 30.0, (H - 1) / 2], [0, 0, 1]]).expand(b, t, 3, 3)
    angle = torch.linspace(0.0, 0.3, t)
    R = torch.stack([torch.tensor([[c, 0, s_], [0, 1, 0], [-s_, 0, c]]) for c, s_ in zip(angle.cos(), angle.sin())])
    cam = torch.cat((R, torch.tensor([0.1, 0.0, 0.0]).expand(t, 3)[..., None]), dim=-1).expand(b, t, 3, 4)
    return images, target_rays(K, cam, H, W)


@pytest.fixture(scope="module")
def models():
    vggt = _tiny(VGGT, seed=1)
    return vggt, VGGTNVS.from_vggt(vggt)


def test_shapes(models):
    _, nvs = models
    images, rays = _inputs(b=2, s=2, t=3)
    assert rays.shape == (2, 3, 6, H, W)
    out = nvs(images, rays)
    assert out["rgb"].shape == (2, 3, 3, H, W)
    assert (out["rgb"] > 0).all() and (out["rgb"] < 1).all()
    assert out["target_depth"].shape == (2, 3, H, W, 1) and out["target_depth_conf"].shape == (2, 3, H, W)
    assert out["depth"].shape == (2, 2, H, W, 1) and out["pose_enc"].shape == (2, 2, 9)
    assert out["world_points"].shape == (2, 2, H, W, 3)
    with pytest.raises(ValueError, match="target_rays"):
        nvs(images, rays[..., :14])


def test_vggt_state_dict_loads_strictly_into_the_shared_part(models):
    vggt, nvs = models
    sd = vggt.state_dict()
    assert set(nvs.shared_keys()) == set(sd)
    for k, v in sd.items():
        assert torch.equal(nvs.state_dict()[k], v), k
    fresh = _tiny(VGGTNVS, seed=5)
    result = fresh.load_state_dict(sd)
    assert result.unexpected_keys == [] and result.missing_keys and all(k.startswith("nvs.") for k in result.missing_keys)
    fresh.load_state_dict(nvs.state_dict())  # a full VGGTNVS state dict loads strictly too
    bad = dict(sd)
    bad.pop(next(iter(bad)))
    with pytest.raises(WeightsError, match="missing"):
        fresh.load_state_dict(bad)
    with pytest.raises(WeightsError, match="unexpected"):
        fresh.load_state_dict({**sd, "extra.weight": torch.zeros(1)})


def test_without_targets_the_outputs_are_vggts(models):
    vggt, nvs = models
    images, _ = _inputs()
    vggt.eval(), nvs.eval()
    with torch.no_grad():
        a, b = vggt(images), nvs(images)
    for k in ("pose_enc", "depth", "depth_conf", "world_points", "world_points_conf"):
        torch.testing.assert_close(b[k], a[k], rtol=0, atol=0)
    layers = nvs.aggregator(images)
    mine = nvs._aggregate(images, None, set(range(nvs.config.depth)), None)
    for x, y in zip(layers, mine):
        assert torch.equal(x, y)
    vggt.train(), nvs.train()


def test_gradients_reach_new_params_and_frozen_aggregator_gets_none():
    nvs = _tiny(VGGTNVS)
    images, rays = _inputs()
    out = nvs(images, rays)
    (out["rgb"].mean() + out["target_depth"].mean()).backward()
    for name, p in nvs.named_parameters():
        if name.startswith("nvs."):
            assert p.grad is not None and torch.isfinite(p.grad).all(), name
    assert nvs.nvs.ray_embed.weight.grad.abs().sum() > 0
    assert nvs.aggregator.frame_blocks[0].attn.qkv.weight.grad is not None
    nvs.zero_grad(set_to_none=True)
    nvs.freeze_aggregator()
    out = nvs(images, rays)
    out["rgb"].mean().backward()
    assert all(p.grad is None for p in nvs.aggregator.parameters())
    assert nvs.nvs.ray_embed.weight.grad is not None and nvs.nvs.rgb_out[0].weight.grad is not None


def test_from_pretrained_reads_a_vggt_checkpoint(tmp_path, models):
    vggt, _ = models
    vggt.save_pretrained(tmp_path / "ck")
    loaded = VGGTNVS.from_pretrained(tmp_path / "ck")
    for k, v in vggt.state_dict().items():
        assert torch.equal(loaded.state_dict()[k], v)


def test_gradient_checkpointing_gives_the_same_gradients():
    a = _tiny(VGGTNVS)
    torch.manual_seed(0)
    b = VGGTNVS("tiny", enable_track=False, gradient_checkpointing=True)
    b.load_state_dict(a.state_dict())
    images, rays = _inputs()
    for m in (a, b):
        m(images, rays)["rgb"].mean().backward()
    for (name, p), q in zip(a.named_parameters(), b.parameters()):
        if p.grad is not None:
            torch.testing.assert_close(p.grad, q.grad, rtol=1e-5, atol=1e-7, msg=name)


def test_heads_selects_outputs(models):
    _, nvs = models
    images, rays = _inputs()
    out = nvs(images, rays, heads={"rgb"})
    assert set(out) == {"rgb"}
    full = nvs(images, rays)
    torch.testing.assert_close(out["rgb"], full["rgb"])
    with pytest.raises(ValueError, match="heads"):
        nvs(images, rays, heads={"nope"})
