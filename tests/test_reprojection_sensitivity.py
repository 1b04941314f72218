"""scripts/reprojection_sensitivity.py: its errors are the sizes it names, and they cost the reprojection."""
import importlib.util
import math
from pathlib import Path

import torch

from distill.data import make_scene, write_scene_dataset
from distill.geometry import rotation_angle_deg
from renderers import Camera, GLRenderer

ROOT = Path(__file__).resolve().parents[1]


def _script():
    spec = importlib.util.spec_from_file_location("reprojection_sensitivity",
                                                  ROOT / "scripts" / "reprojection_sensitivity.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_the_spoilt_geometry_errs_by_the_amount_named_and_costs_the_reprojection(tmp_path, capsys):
    rs = _script()
    g = torch.Generator().manual_seed(0)
    cams = Camera.orbit(4, 3.0, elevation_deg=25, width=42, height=42)
    E = cams.cam_from_world[None].float()
    t = rs.turned(E, 2.0, g)
    assert torch.equal(t[0, 0], E[0, 0])                                     # the first camera is the world
    ang = rotation_angle_deg(t[0, 1:, :, :3].double(), E[0, 1:, :, :3].double())
    assert torch.allclose(ang, torch.full_like(ang, 2.0), atol=1e-3)
    centre = lambda e: -(e[..., :3].transpose(-1, -2) @ e[..., 3:])[..., 0]   # noqa: E731
    assert torch.allclose(centre(t[0]), centre(E[0]), atol=1e-5)            # turned about their own centres
    f = rs.smooth_field((1, 2, 42, 42), 0.05, g)
    assert abs(float(f.log().flatten(1).std(1).mean()) - 0.05) < 1e-3
    # end to end on one rendered scene: the true geometry reprojects better than any spoilt one
    proc = make_scene(3)
    views = Camera.orbit(12, 3.4, elevation_deg=30, target=proc.center.tolist(), width=64, height=64)[:6]
    res = GLRenderer().render(proc.scene, views)
    write_scene_dataset(tmp_path / "scene_0000", res.rgb, views, res.depth, res.mask)
    assert rs.main(["--data", str(tmp_path), "--sources", "3", "--targets", "3", "--rotation-deg", "10",
                    "--depth-sigma", "0.1", "--scale-error", "0.1"]) == 0
    lines = capsys.readouterr().out.splitlines()
    rows = [line.split("|") for line in lines if line.startswith("| ") and "dB" not in line]
    psnr = {r[1].strip(): float(r[2]) for r in rows if r[2].strip() and r[2].strip()[0].isdigit()}
    base = psnr.pop("none (the true geometry)")
    assert math.isfinite(base) and len(psnr) == 3
    assert all(v < base for v in psnr.values()), (base, psnr)
