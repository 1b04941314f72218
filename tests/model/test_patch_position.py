"""The conv patches' position features (config patch_pos_embed="sincos", model.layers.PatchPosition)."""
import math

import pytest
import torch

from model import VGGT
from model.config import get_config
from model.layers import ConvPatchEmbed, PatchPosition
from model.nvs import VGGTNVS


def test_features_are_centred_sine_cosine_in_the_convolutions_order():
    pos = PatchPosition(16, bands=4, min_wavelength=3.0, max_wavelength=24.0)
    rows, cols = 3, 5
    f = pos.features(rows, cols)
    assert f.shape == (rows * cols, 16)
    assert torch.allclose(pos.frequencies, 2 * math.pi / torch.tensor([3.0, 6.0, 12.0, 24.0]))
    for r in range(rows):
        for c in range(cols):
            x, y = c - (cols - 1) / 2, r - (rows - 1) / 2
            row = f[r * cols + c]  # the index the convolution's flatten gives patch (r, c)
            assert row[0] == pytest.approx(math.sin(2 * math.pi * x / 3.0), abs=1e-6)
            assert row[4] == pytest.approx(math.cos(2 * math.pi * x / 3.0), abs=1e-6)
            assert row[8 + 3] == pytest.approx(math.sin(2 * math.pi * y / 24.0), abs=1e-6)
            assert row[12 + 3] == pytest.approx(math.cos(2 * math.pi * y / 24.0), abs=1e-6)
    # the centre patch of an odd grid sits at 0: sines 0, cosines 1
    centre = f[(rows // 2) * cols + cols // 2]
    assert torch.allclose(centre[:4], torch.zeros(4)) and torch.allclose(centre[4:8], torch.ones(4))


def test_position_puts_where_a_patch_lies_into_its_token():
    torch.manual_seed(0)
    plain, placed = ConvPatchEmbed(14, 32), ConvPatchEmbed(14, 32, position=True)
    placed.proj.load_state_dict(plain.proj.state_dict())
    x = torch.full((1, 3, 42, 56), 0.3)  # every patch alike
    assert torch.equal(plain(x), placed(x))  # zero-initialised: nothing changes until it trains
    assert torch.allclose(plain(x), plain(x)[:, :1].expand(-1, 12, -1))  # tokens cannot tell patches apart
    torch.nn.init.normal_(placed.position.proj.weight)
    tokens = placed(x)[0]
    assert torch.cdist(tokens, tokens).add(torch.eye(12) * 1e3).min() > 1e-3  # now every patch differs


def test_a_checkpoint_without_position_loads_and_computes_the_same():
    torch.manual_seed(1)
    base = VGGTNVS(get_config("tiny", enable_track=False)).eval()
    with_pos = VGGTNVS(get_config("tiny", enable_track=False, patch_pos_embed="sincos")).eval()
    missing, unexpected = with_pos.load_state_dict(base.state_dict())
    assert not unexpected and not missing
    images = torch.rand(1, 3, 3, 42, 56)
    with torch.no_grad():
        a, b = base(images, heads={"camera", "depth"}), with_pos(images, heads={"camera", "depth"})
    assert torch.equal(a["pose_enc"], b["pose_enc"]) and torch.equal(a["depth"], b["depth"])
    # and it trains: the camera loss reaches the (zero) projection
    with_pos.train()
    with_pos(images, heads={"camera"})["pose_enc"].square().sum().backward()
    assert with_pos.aggregator.patch_embed.position.proj.weight.grad.abs().max() > 0
    # a VGGT checkpoint too; and a saved model with position keeps it
    vggt = VGGT(get_config("tiny", enable_track=False, patch_pos_embed="sincos"))
    vggt.load_state_dict(VGGT(get_config("tiny", enable_track=False)).state_dict())
    assert "aggregator.patch_embed.position.proj.weight" in vggt.state_dict()


def test_saved_and_loaded_with_its_config(tmp_path):
    torch.manual_seed(2)
    model = VGGT(get_config("tiny", enable_track=False, patch_pos_embed="sincos"))
    torch.nn.init.normal_(model.aggregator.patch_embed.position.proj.weight)
    model.save_pretrained(tmp_path / "m")
    again = VGGT.from_pretrained(tmp_path / "m")
    assert again.config.patch_pos_embed == "sincos"
    assert torch.equal(again.aggregator.patch_embed.position.proj.weight,
                       model.aggregator.patch_embed.position.proj.weight)


def test_bad_settings_are_refused():
    with pytest.raises(ValueError, match="patch_pos_embed"):
        get_config("tiny", patch_pos_embed="learned")
    with pytest.raises(ValueError, match="needs patch_embed='conv'"):
        get_config("tiny-dino", patch_pos_embed="sincos")
