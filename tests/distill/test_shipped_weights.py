"""distill.weights: the shipped weights load, and pack_weights halves a trained model folder faithfully."""
import pytest
import torch

from distill.weights import pack_weights, shipped_weights


def test_pack_weights_halves_and_loads_back(tmp_path):
    from model.nvs import VGGTNVS

    torch.manual_seed(0)
    model = VGGTNVS("tiny", enable_track=False, nvs_warp=True).eval()
    model.save_pretrained(tmp_path / "run")
    (tmp_path / "ship").mkdir()
    (tmp_path / "ship" / "README.md").write_text("kept")
    pack_weights(tmp_path / "run", tmp_path / "ship")
    assert (tmp_path / "ship" / "README.md").read_text() == "kept"
    assert not list((tmp_path / "ship").glob(".*.tmp"))
    full = (tmp_path / "run" / "model.safetensors").stat().st_size
    half = (tmp_path / "ship" / "model.safetensors").stat().st_size
    assert 0.45 < half / full < 0.55
    packed = VGGTNVS.from_pretrained(tmp_path / "ship")
    assert packed.config == model.config
    for k, v in model.state_dict().items():
        assert torch.allclose(packed.state_dict()[k], v, rtol=1e-3, atol=1e-4), k
    with pytest.raises(FileNotFoundError, match="config.json"):
        pack_weights(tmp_path / "nothing", tmp_path / "x")


def test_the_shipped_weights_load_as_vggtnvs():
    from model.nvs import VGGTNVS

    found = shipped_weights()
    assert found is not None
    model = VGGTNVS.from_pretrained(found[0])
    assert sum(p.numel() for p in model.parameters()) > 1e6


def test_pack_weights_command_reports_bad_input_in_one_line(tmp_path):
    import subprocess
    import sys

    r = subprocess.run([sys.executable, "-m", "distill.weights", str(tmp_path / "missing"), str(tmp_path / "out")],
                       capture_output=True, text=True)
    assert r.returncode == 2 and "Traceback" not in r.stderr
    assert r.stderr.strip().count("\n") == 0 and "config.json" in r.stderr
    assert not (tmp_path / "out").exists()


def test_the_shipped_weights_keep_what_the_geometry_shows():
    """Consistency by construction: given the true geometry's reprojection, the shipped model's views agree
    with it where it is valid far better than its generator alone, and than its own rays-only behaviour."""
    from distill.data import make_scene
    from distill.teacher import reproject
    from model.nvs import VGGTNVS
    from renderers import GLRenderer

    model = VGGTNVS.from_pretrained(shipped_weights()[0])
    assert model.config.nvs_condition == "reprojection" and model.config.nvs_warp
    proc = make_scene(1003)
    ring = proc.orbit(8, 126, 126)
    res = GLRenderer().render(proc.scene, ring)
    # the first camera is the world, scaled so that the source points lie at mean distance 1 (VGGT's frame)
    from distill.geometry import GeometrySource
    src = GeometrySource.oracle(res.rgb[[0, 2, 4, 6]], ring[[0, 2, 4, 6]], res.depth[[0, 2, 4, 6]])
    tgt = src.to_canonical(ring[[1, 5]])
    images = src.images.permute(0, 3, 1, 2)[None]
    K, E, tK, tE = src.cameras.K[None], src.cameras.cam_from_world[None], tgt.K[None], tgt.cam_from_world[None]
    rep = reproject(images, src.depth[None], K, E, tK, tE)
    with torch.no_grad():
        out = model(images, target_cameras=(tK, tE), source_cameras=(K, E), source_depth=src.depth[None],
                    target_reprojection=rep.model_input())
        rays_only = model(images, target_cameras=(tK, tE), source_cameras=(K, E))

    def psnr(x):
        return float(-10 * torch.log10(((x - rep.rgb) ** 2).mean(2)[rep.valid].mean()))

    assert rep.valid.float().mean() > 0.3
    assert psnr(out["rgb"]) > 27.0
    assert psnr(out["rgb"]) > psnr(out["rgb_generated"]) + 8.0
    assert psnr(out["rgb"]) > psnr(rays_only["rgb"]) + 3.0
