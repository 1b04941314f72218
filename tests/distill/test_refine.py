"""`distill refine`: the texture optimised through Mitsuba lowers the reprojection error (through the CLI)."""
import json

from distill.cli import main
from distill.data import make_scene, write_scene_dataset
from renderers import GLRenderer


def test_refine_command_lowers_reprojection_error(tmp_path, capsys):
    proc = make_scene(4, unlit=True)
    cams = proc.orbit(4, 48, 48)
    res = GLRenderer(supersample=3).render(proc.scene, cams)
    write_scene_dataset(tmp_path / "scene", res.rgb, cams, res.depth, res.mask)
    args = ["refine", str(tmp_path / "scene"), "--out", str(tmp_path / "out"), "--steps", "6", "--lr", "0.05",
            "--texture", "128", "--faces", "4000", "--spp", "2"]
    assert main(args) == 0
    log = json.loads((tmp_path / "out" / "refine.json").read_text())
    assert log["mse"][-1] < 0.8 * log["mse"][0]
    assert (tmp_path / "out" / "refined.glb").stat().st_size > 1000
    assert "->" in capsys.readouterr().out
    assert main(args) == 2  # outputs exist: refused without --overwrite
