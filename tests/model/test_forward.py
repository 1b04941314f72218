"""Forward contract of the tiny configs: shapes, dtypes, batching, determinism, chunking, errors, gradients."""
import time

import pytest
import torch

from model import VGGT
from model.aggregator import Aggregator
from model.config import get_config


def test_unbatched_output_shapes_and_dtypes(tiny, frames):
    q = torch.tensor([[10.0, 20.0], [50.5, 60.0], [100.0, 3.0]])
    out = tiny(frames, query_points=q)
    s, h, w = 2, 112, 112
    shapes = {"pose_enc": (1, s, 9), "depth": (1, s, h, w, 1), "depth_conf": (1, s, h, w),
              "world_points": (1, s, h, w, 3), "world_points_conf": (1, s, h, w), "track": (1, s, 3, 2),
              "vis": (1, s, 3), "conf": (1, s, 3), "images": (1, s, 3, h, w)}
    for key, shape in shapes.items():
        assert tuple(out[key].shape) == shape, key
        assert out[key].dtype == torch.float32, key
    assert len(out["pose_enc_list"]) == 4 and torch.equal(out["pose_enc_list"][-1], out["pose_enc"])
    assert (out["depth"] > 0).all() and (out["depth_conf"] > 1).all() and (out["world_points_conf"] > 1).all()
    assert ((out["vis"] > 0) & (out["vis"] < 1)).all()
    assert (out["pose_enc"][..., 7:] >= 0).all()  # FoVs through ReLU
    # frame 0 of a track is the query itself
    assert torch.allclose(out["track"][0, 0], q)


def test_batched_matches_per_scene(tiny, frames):
    other = frames.flip(-1)
    batch = torch.stack((frames, other))
    q = torch.tensor([[[5.0, 5.0], [30.0, 70.0]], [[40.0, 8.0], [90.0, 90.0]]])
    out = tiny(batch, query_points=q)
    assert out["depth"].shape == (2, 2, 112, 112, 1) and out["track"].shape == (2, 2, 2, 2)
    single = tiny(other, query_points=q[1])
    for key in ("pose_enc", "depth", "world_points", "world_points_conf", "track", "vis"):
        assert torch.allclose(out[key][1], single[key][0], atol=1e-4, rtol=1e-4), key


def test_unbatched_queries_apply_to_every_scene(tiny, frames):
    out = tiny(torch.stack((frames, frames)), query_points=torch.tensor([[3.0, 4.0]]))
    assert out["track"].shape == (2, 2, 1, 2)


@pytest.mark.parametrize("s", [1, 3])
def test_frame_counts_and_no_queries(tiny, s):
    out = tiny(torch.rand(s, 3, 56, 84))
    assert out["world_points"].shape == (1, s, 56, 84, 3)
    assert "track" not in out and "vis" not in out


def test_deterministic(frames):
    torch.manual_seed(3)
    a = VGGT.from_config("tiny").eval()
    torch.manual_seed(3)
    b = VGGT.from_config("tiny").eval()
    q = torch.tensor([[20.0, 30.0]])
    oa, ob, oa2 = a(frames, q), b(frames, q), a(frames, q)
    for key in ("pose_enc", "depth", "world_points", "track", "vis", "conf"):
        assert torch.equal(oa[key], ob[key]) and torch.equal(oa[key], oa2[key]), key


def test_dpt_frame_chunking_does_not_change_results(tiny):
    x = torch.rand(5, 3, 42, 56, generator=torch.Generator().manual_seed(4))
    q = torch.tensor([[10.0, 10.0]])
    whole = tiny(x, q)
    chunked = VGGT.from_config("tiny", dpt_chunk_frames=2).eval()
    chunked.load_state_dict(tiny.state_dict())
    parts = chunked(x, q)
    for key in ("depth", "depth_conf", "world_points", "track"):
        assert torch.allclose(whole[key], parts[key], atol=1e-5), key


def test_aggregator_keeps_only_requested_layers_in_requested_dtype():
    torch.manual_seed(0)
    agg = Aggregator(get_config("tiny")).eval()
    x = torch.rand(1, 2, 3, 28, 42)
    with torch.no_grad(), torch.autocast("cpu", dtype=torch.bfloat16):
        layers = agg(x, keep={1, 3}, store_dtype=torch.bfloat16)
    assert [l is None for l in layers] == [True, False, True, False]
    assert layers[3].dtype == torch.bfloat16 and layers[3].shape == (1, 2, 5 + 6, 256)


def test_heads_run_fp32_on_bf16_tokens(tiny, frames):
    agg_layers = tiny.aggregator(frames[None], keep=set(tiny.config.dpt_layers), store_dtype=torch.bfloat16)
    depth, conf = tiny.depth_head(agg_layers, frames[None], tiny.aggregator.patch_start_idx)
    assert depth.dtype == conf.dtype == torch.float32


def test_training_mode_gradients_and_no_images_key(frames):
    torch.manual_seed(0)
    m = VGGT.from_config("tiny").train()
    x = frames.clone().requires_grad_(True)
    out = m(x, query_points=torch.tensor([[30.0, 30.0]]))
    assert "images" not in out
    loss = out["depth"].mean() + out["world_points"].mean() + out["pose_enc"].sum() + out["track"].sum()
    loss.backward()
    assert x.grad is not None and torch.isfinite(x.grad).all() and x.grad.abs().sum() > 0
    assert m.aggregator.frame_blocks[0].attn.qkv.weight.grad is not None
    assert m.camera_head.pose_branch.fc2.weight.grad.abs().sum() > 0


def test_infer_is_inference_mode(tiny, frames):
    out = tiny.infer(frames)
    assert out["depth"].is_inference() and not tiny.training


@pytest.mark.parametrize("shape", [(3, 112, 112), (2, 1, 112, 112), (2, 3, 100, 112), (1, 2, 3, 112, 113),
                                   (1, 1, 2, 3, 14, 14), (0, 3, 14, 14)])
def test_bad_image_shapes_raise(tiny, shape):
    with pytest.raises(ValueError, match="images must have shape"):
        tiny(torch.rand(shape))


def test_bad_inputs_raise(tiny, frames):
    with pytest.raises(ValueError, match="floating point"):
        tiny((frames * 255).to(torch.uint8))
    with pytest.raises(TypeError):
        tiny(frames.numpy())
    for q in (torch.rand(3), torch.rand(3, 3), torch.rand(2, 3, 2), torch.rand(1, 0, 2)):
        with pytest.raises(ValueError, match="query_points"):
            tiny(frames, query_points=q)


def test_images_too_small_for_the_tracker_raise():
    m = VGGT.from_config("tiny", corr_levels=5).eval()
    m(torch.rand(1, 3, 28, 28))  # fine without queries
    with pytest.raises(ValueError, match="tracking needs images at least 32 pixels"):
        m(torch.rand(1, 3, 28, 28), query_points=torch.rand(2, 2))


def test_tiny_dino_runs_at_non_square_size():
    torch.manual_seed(0)
    m = VGGT.from_config("tiny-dino").eval()
    out = m(torch.rand(2, 3, 98, 224))
    assert out["depth"].shape == (1, 2, 98, 224, 1)


def test_tiny_is_fast_on_cpu(tiny, frames):
    """Under a second on 2 cores, counted as CPU time (the test machine is shared, so wall time is noisy)."""
    q = torch.rand(8, 2, generator=torch.Generator().manual_seed(0)) * 100
    cpu = []
    with torch.inference_mode():
        for _ in range(6):  # the first calls warm up kernels
            t0 = time.process_time()
            tiny(frames, q)
            cpu.append(time.process_time() - t0)
    assert min(cpu) < 2.0, f"tiny forward used {min(cpu):.2f} CPU-seconds for 2 frames at 112x112"
