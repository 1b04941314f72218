"""The inference path's in-place memory savings change no number; `global_frame_layers` (off by default) is exact
when off and, when on, makes the chosen global blocks attend within frames."""
import pytest
import torch

from model import VGGT, get_config


def test_inference_path_equals_the_autograd_path_bit_for_bit(tiny, frames):
    """Block, Mlp, RoPE and the DPT head update their own fresh tensors in place only without a graph."""
    q = torch.tensor([[20.0, 30.0], [60.0, 50.0]])
    with torch.no_grad():
        fast = tiny(frames, q)
    slow = tiny(frames, q)  # eval mode with gradients on: the out-of-place branches
    for key in ("pose_enc", "depth", "depth_conf", "world_points", "world_points_conf", "track", "vis", "conf"):
        assert torch.equal(fast[key], slow[key].detach()), key


def test_training_backward_still_works_through_the_in_place_ops(frames):
    torch.manual_seed(0)
    model = VGGT.from_config("tiny", gradient_checkpointing=False).train()
    out = model(frames)
    (out["depth"].mean() + out["world_points"].mean() + out["pose_enc"].mean()).backward()
    assert all(p.grad is not None and torch.isfinite(p.grad).all()
               for n, p in model.named_parameters() if n.startswith(("aggregator.global_blocks", "depth_head")))


def test_global_frame_layers_off_is_the_exact_model(tiny, frames):
    assert get_config("vggt-1b").global_frame_layers == 0
    approx = VGGT.from_config("tiny", global_frame_layers=2).eval()
    approx.load_state_dict(tiny.state_dict())
    exact = tiny(frames)
    approx.aggregator.global_frame_layers = 0
    assert torch.equal(approx(frames)["depth"], exact["depth"])
    approx.aggregator.global_frame_layers = 2
    assert not torch.equal(approx(frames)["depth"], exact["depth"])


def test_all_global_layers_as_frame_attention_make_frames_independent(tiny):
    """With every global block frame-local, a frame's depth no longer depends on the other frames (the dense
    heads are per frame), so swapping frames 2 and 3 swaps their depth maps exactly as computed alone."""
    x = torch.rand(3, 3, 56, 56, generator=torch.Generator().manual_seed(3))
    swapped = x[[0, 2, 1]]
    model = VGGT.from_config("tiny", global_frame_layers=tiny.config.depth).eval()
    model.load_state_dict(tiny.state_dict())
    a, b = model(x)["depth"][0], model(swapped)["depth"][0]
    assert torch.allclose(a[1], b[2], atol=1e-6) and torch.allclose(a[2], b[1], atol=1e-6)
    ea, eb = tiny(x)["depth"][0], tiny(swapped)["depth"][0]
    assert not torch.equal(ea[1], eb[2])  # the exact model's global attention mixes frames


@pytest.mark.parametrize("k", [-1, 5])
def test_global_frame_layers_out_of_range_is_refused(k):
    with pytest.raises(ValueError, match="global_frame_layers"):
        get_config("tiny", global_frame_layers=k)
