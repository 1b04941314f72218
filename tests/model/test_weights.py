"""Loading checkpoints: every format the loader reads, and every way a file can be wrong."""
import json

import pytest
import torch
from safetensors.torch import save_file

from model import VGGT, WeightsError


@pytest.fixture(scope="module")
def small():
    torch.manual_seed(0)
    return VGGT.from_config("tiny").eval()


@pytest.fixture
def sd(small):
    return {k: v.clone() for k, v in small.state_dict().items()}


def same_weights(a, b):
    sa, sb = a.state_dict(), b.state_dict()
    return sa.keys() == sb.keys() and all(torch.equal(sa[k], sb[k]) for k in sa)


def test_pt_safetensors_wrapped_and_folder(tmp_path, small, sd):
    torch.save(sd, tmp_path / "w.pt")
    assert same_weights(VGGT.from_pretrained(tmp_path / "w.pt", config="tiny"), small)
    torch.save({"model": sd, "epoch": 3}, tmp_path / "wrapped.pth")
    assert same_weights(VGGT.from_pretrained(tmp_path / "wrapped.pth", config="tiny"), small)
    torch.save({"state_dict": sd, "optimizer": {}}, tmp_path / "wrapped2.pth")
    assert same_weights(VGGT.from_pretrained(tmp_path / "wrapped2.pth", config="tiny"), small)
    save_file(sd, tmp_path / "w.safetensors")
    m = VGGT.from_pretrained(tmp_path / "w.safetensors", config="tiny")
    assert same_weights(m, small) and not m.training
    folder = small.save_pretrained(tmp_path / "folder")
    assert sorted(p.name for p in folder.iterdir()) == ["config.json", "model.safetensors"]
    loaded = VGGT.from_pretrained(folder)  # config from config.json
    assert loaded.config == small.config and same_weights(loaded, small)
    x = torch.rand(2, 3, 28, 42)
    assert torch.equal(loaded(x)["depth"], small(x)["depth"])


def test_a_weights_file_takes_the_config_json_beside_it(tmp_path, small):
    from model.nvs import VGGTNVS
    folder = small.save_pretrained(tmp_path / "folder")
    for cls in (VGGT, VGGTNVS):
        loaded = cls.from_pretrained(folder / "model.safetensors")  # the file alone: config.json beside it
        assert loaded.config == small.config
    assert same_weights(VGGT.from_pretrained(folder / "model.safetensors"), small)
    # the same file without its config.json: the official 1B config is assumed, and the error says how to fix it
    lone = tmp_path / "lone"
    lone.mkdir()
    (lone / "model.safetensors").write_bytes((folder / "model.safetensors").read_bytes())
    for cls in (VGGT, VGGTNVS):
        with pytest.raises(WeightsError, match="no config.json beside the weights.*--config NAME"):
            cls.from_pretrained(lone / "model.safetensors")
    with pytest.raises(WeightsError) as err:  # a config given explicitly: no hint about a missing config.json
        VGGT.from_pretrained(lone / "model.safetensors", config="small")
    assert "config.json" not in str(err.value)


def test_half_precision_checkpoint_loads_as_fp32(tmp_path, sd, small):
    torch.save({k: v.half() for k, v in sd.items()}, tmp_path / "half.pt")
    m = VGGT.from_pretrained(tmp_path / "half.pt", config="tiny")
    assert all(p.dtype == torch.float32 for p in m.parameters())


def test_missing_file_and_folder(tmp_path):
    with pytest.raises(WeightsError, match=r"nope\.pt: no such file"):
        VGGT.from_pretrained(tmp_path / "nope.pt")
    (tmp_path / "empty_folder").mkdir()
    with pytest.raises(WeightsError, match="folder holds none of model.safetensors"):
        VGGT.from_pretrained(tmp_path / "empty_folder")
    (tmp_path / "bad_config").mkdir()
    (tmp_path / "bad_config" / "config.json").write_text("{not json")
    with pytest.raises(WeightsError, match="config.json: not readable JSON"):
        VGGT.from_pretrained(tmp_path / "bad_config")


def test_truncated_files(tmp_path, sd):
    torch.save(sd, tmp_path / "full.pt")
    data = (tmp_path / "full.pt").read_bytes()
    (tmp_path / "cut.pt").write_bytes(data[: len(data) // 2])
    with pytest.raises(WeightsError, match=r"cut\.pt: not a readable PyTorch checkpoint, truncated or foreign"):
        VGGT.from_pretrained(tmp_path / "cut.pt", config="tiny")
    save_file(sd, tmp_path / "full.safetensors")
    data = (tmp_path / "full.safetensors").read_bytes()
    (tmp_path / "cut.safetensors").write_bytes(data[: len(data) - 1000])
    with pytest.raises(WeightsError, match=r"cut\.safetensors: not a readable safetensors file"):
        VGGT.from_pretrained(tmp_path / "cut.safetensors", config="tiny")
    (tmp_path / "empty.pt").write_bytes(b"")
    with pytest.raises(WeightsError, match="empty"):
        VGGT.from_pretrained(tmp_path / "empty.pt")


def test_foreign_files(tmp_path):
    (tmp_path / "notes.pt").write_text("hello, not a checkpoint")
    with pytest.raises(WeightsError, match=r"notes\.pt: not a readable PyTorch checkpoint"):
        VGGT.from_pretrained(tmp_path / "notes.pt")
    (tmp_path / "weights.npy").write_bytes(b"\x93NUMPY\x01\x00")
    with pytest.raises(WeightsError, match="not a checkpoint"):
        VGGT.from_pretrained(tmp_path / "weights.npy")
    torch.save([torch.zeros(1)], tmp_path / "list.pt")
    with pytest.raises(WeightsError, match="holds a list, not a state dict"):
        VGGT.from_pretrained(tmp_path / "list.pt")
    torch.save({"model": {"a": torch.zeros(1)}, "state_dict": {"b": torch.zeros(1)}}, tmp_path / "two.pt")
    with pytest.raises(WeightsError, match="ambiguous"):
        VGGT.from_pretrained(tmp_path / "two.pt")
    # another network's state dict
    torch.save(torch.nn.Linear(3, 4).state_dict(), tmp_path / "linear.pt")
    with pytest.raises(WeightsError) as info:
        VGGT.from_pretrained(tmp_path / "linear.pt", config="tiny")
    msg = str(info.value)
    assert "linear.pt" in msg and "first missing 'aggregator.camera_token'" in msg
    assert "first unexpected 'weight'" in msg and "\n" not in msg


def test_wrong_keys_and_shapes(tmp_path, sd):
    bad = dict(sd)
    bad["extra.weight"] = torch.zeros(2)
    del bad["depth_head.norm.bias"]
    bad["camera_head.embed_pose.weight"] = torch.zeros(3, 3)
    torch.save(bad, tmp_path / "bad.pt")
    with pytest.raises(WeightsError) as info:
        VGGT.from_pretrained(tmp_path / "bad.pt", config="tiny")
    msg = str(info.value)
    assert "bad.pt" in msg and "1 missing, 1 unexpected, 1 mis-shaped" in msg
    assert "first missing 'depth_head.norm.bias'" in msg and "first unexpected 'extra.weight'" in msg
    assert "first mis-shaped 'camera_head.embed_pose.weight' (given [3, 3], model [256, 9])" in msg
    # the official architecture rejects tiny weights by shape, naming the file
    torch.save(sd, tmp_path / "tiny.pt")
    with pytest.raises(WeightsError, match=r"tiny\.pt: not a checkpoint of this VGGT config"):
        VGGT.from_pretrained(tmp_path / "tiny.pt")


def test_load_state_dict_strict_raises_weights_error(sd):
    m = VGGT.from_config("tiny")
    bad = dict(sd)
    bad.pop("aggregator.camera_token")
    with pytest.raises(WeightsError, match="first missing 'aggregator.camera_token'"):
        m.load_state_dict(bad)
    assert isinstance(WeightsError("x"), ValueError)
    m.load_state_dict(sd, strict=True)


def test_config_json_fields_and_unknown_keys(tmp_path, small):
    folder = small.save_pretrained(tmp_path / "f")
    cfg = json.loads((folder / "config.json").read_text())
    cfg["unrelated_key"] = 1  # ignored: the weights decide whether the folder fits
    (folder / "config.json").write_text(json.dumps(cfg))
    assert VGGT.from_pretrained(folder).config == small.config


@pytest.mark.parametrize("umask, mode", [(0o022, 0o644), (0o077, 0o600)])
def test_save_pretrained_files_get_the_umasks_mode(tmp_path, small, umask, mode):
    import os
    import stat

    old = os.umask(umask)
    try:
        folder = small.save_pretrained(tmp_path / "w")
    finally:
        os.umask(old)
    assert {p.name: oct(stat.S_IMODE(p.stat().st_mode)) for p in folder.iterdir()} == \
        {"config.json": oct(mode), "model.safetensors": oct(mode)}
