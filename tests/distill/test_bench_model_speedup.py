"""distill bench model (deterministic weights, bad input) and distill bench speedup (the exact row agrees with
itself, the approximate rows are faster or as fast and disagree; CSV written)."""
import csv

import pytest
import torch

from distill.bench.model import deterministic_weights
from distill.cli import main
from model import VGGT


def test_deterministic_weights_depend_on_the_key_only():
    a, b = VGGT.from_config("tiny"), VGGT.from_config("tiny", enable_track=False)
    deterministic_weights(a)
    deterministic_weights(b)
    sa, sb = a.state_dict(), b.state_dict()
    assert all(torch.equal(sa[k], sb[k]) for k in sb)
    assert torch.allclose(sa["aggregator.frame_blocks.0.ls1.gamma"].mean(), torch.tensor(0.01), atol=0.01)
    assert torch.allclose(sa["aggregator.frame_blocks.0.norm1.weight"].mean(), torch.tensor(1.0), atol=0.01)


@pytest.mark.parametrize("argv, message", [
    (["--dtype", "bf16", "--device", "cpu"], "--dtype bf16"),
    (["--config", "tiny", "--release", "/nonexistent"], "--release"),
    (["--size", "100"], "--size"),
])
def test_bench_model_bad_input_is_one_line(capsys, argv, message):
    assert main(["bench", "model", *argv]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and message in err[0]


def test_bench_speedup_table_and_csv(capsys, tmp_path):
    out = tmp_path / "speedup.csv"
    assert main(["bench", "speedup", "--config", "tiny", "--frames", "4", "--size", "56", "--scenes", "1",
                 "--layers", "0", "4", "--repeats", "1", "--csv", str(out)]) == 0
    rows = list(csv.DictReader(out.open()))
    assert [int(r["layers"]) for r in rows] == [0, 4]
    exact, approx = rows
    assert float(exact["auc30"]) == 100.0 and float(exact["absrel"]) == 0.0 and float(exact["chamfer_rel"]) < 1e-9
    assert float(approx["absrel"]) > 0.0 and float(approx["chamfer_rel"]) > 0.0
    assert "layers" in capsys.readouterr().out


def test_bench_speedup_refuses_layers_beyond_the_depth(capsys):
    assert main(["bench", "speedup", "--config", "tiny", "--layers", "0", "9"]) == 2
    assert "--layers" in capsys.readouterr().err


def test_tradeoff_speedup_axis_rows_table_and_panel(tmp_path):
    """`bench tradeoff`'s speed-up axis: k = 0 is the exact model (AUC 100, AbsRel 0), k = 4 is not; the rows
    survive the CSV; the markdown has their table; the figure gains one panel (two axes) for them."""
    import argparse
    import math

    from distill.bench import tradeoff

    p = argparse.ArgumentParser()
    tradeoff.add_arguments(p)
    st = tradeoff.settings_from_args(p.parse_args(["--no-render", "--no-bake", "--no-model", "--speedup-layers",
                                                   "4", "--speedup-frames", "4", "--speedup-size", "56"]))
    command = tradeoff.command_for(st)
    assert "--speedup-layers 4" in command and "--no-render" in command
    assert tradeoff.settings_from_args(p.parse_args(command.split()[3:])) == st  # the command reproduces st
    rows, _ = tradeoff.sweep(st, progress=False)
    assert [(r["axis"], r["layers"]) for r in rows] == [("speedup", 0), ("speedup", 4)]  # the exact model first
    exact, approx = rows
    assert exact["auc5"] == 100.0 and exact["auc30"] == 100.0 and exact["absrel"] == 0.0
    assert exact["chamfer_rel"] < 1e-9 and exact["pareto_auc30"] and exact["pareto_absrel"]
    assert approx["absrel"] > 0.0 and approx["auc30"] < 100.0 and approx["time_s"] > 0.0
    image_rows = [tradeoff._row(axis="render", scene="s", setting="a", renderer="gl", integrator="raster",
                                supersample=1, spp=1, max_depth=0, size=8, time_s=0.01, psnr=20.0, ssim=0.8),
                  tradeoff._row(axis="model", scene="random", setting="tiny S=2+1", renderer="model", model="tiny",
                                size=28, time_s=0.1)]
    tradeoff.mark_pareto(image_rows)
    paths = tradeoff.write_outputs(image_rows + rows, [], st, tmp_path)
    back = tradeoff.read_csv(paths["csv"])
    assert [(r["axis"], r["layers"], r["auc30"], r["absrel"]) for r in back[2:]] == \
        [("speedup", 0, 100.0, 0.0), ("speedup", 4, pytest.approx(approx["auc30"], rel=1e-5),
                                       pytest.approx(approx["absrel"], rel=1e-5))]  # CSV: 6 digits
    assert back[0]["layers"] == "" and math.isnan(back[0]["auc30"])
    md = paths["md"].read_text()
    assert "| **0** | 4 | 56 |" in md and "| render | s | 8 |" in md and "AUC@30" in md
    without, with_ = tradeoff.plot(image_rows), tradeoff.plot(image_rows + rows)
    assert len(with_.axes) == len(without.axes) + 2 == 5  # render: 2, speed-up: 2, model bars: 1
    labels = [ax.get_ylabel() for ax in with_.axes]
    assert any("AUC@30" in s for s in labels) and any("AbsRel" in s and "lower is better" in s for s in labels)
    st_off = tradeoff.settings_from_args(p.parse_args(["--no-speedup"]))
    assert st_off.speedup_layers == () and "--no-speedup" in tradeoff.command_for(st_off)


def test_tradeoff_speedup_bad_input_names_the_option():
    import argparse

    from distill.bench import tradeoff
    from distill.errors import DistillError

    p = argparse.ArgumentParser()
    tradeoff.add_arguments(p)
    for argv, match in ((["--speedup-layers", "9"], "--speedup-layers.*0..4"),
                        (["--speedup-size", "50"], "--speedup-size 50.*patch size 14"),
                        (["--speedup-frames", "1"], "--speedup-frames must be >= 2"),
                        (["--speedup-repeats", "0"], "--speedup-repeats")):
        with pytest.raises(DistillError, match=match):
            tradeoff.settings_from_args(p.parse_args(["--quick", *argv]))


def _scenes(root, sizes=((56, 84), (56, 84))):
    """Two held-out-like scenes (GL renders of procedural scenes, 3 views each), the second possibly of another
    size (the table resizes it to the first's)."""
    from distill.data import write_scene_dataset
    from distill.data.scenes import make_scene
    from renderers import GLRenderer

    renderer = GLRenderer()
    for i, (h, w) in enumerate(sizes):
        ps = make_scene(40 + i, unlit=True)
        cams = ps.orbit(3, w, h)
        write_scene_dataset(root / f"scene_{i}", renderer.render(ps.scene, cams).rgb.clamp(0, 1), cams)
    return root


def test_speedup_table_rows_plot_and_page(capsys, tmp_path):
    """One command: every option a row at every frame count; the exact rows agree with themselves (AbsRel 0,
    AUC@30 100, solved AUC@30 100), merging does not; the big architecture's rows carry time and memory only; the
    plot is written, the page carries the command that makes it and the table."""
    data = _scenes(tmp_path / "data", sizes=((56, 84), (84, 56)))
    csv_path, png, md = tmp_path / "t.csv", tmp_path / "t.png", tmp_path / "t.md"
    argv = ["--data", str(data), "--frames", "2", "5", "--options", "exact", "merge0.9", "--repeats", "0",
            "--big-config", "tiny-dino", "--big-frames", "2", "--big-size", "28", "--big-options", "exact",
            "--threads", "2", "--csv", str(csv_path), "--plot", str(png), "--md", str(md)]
    assert main(["bench", "speedup", *argv, "--machine", "test CPU"]) == 0
    rows = list(csv.DictReader(csv_path.open()))
    assert [(r["model"], r["option"], r["frames"]) for r in rows] == \
        [("tiny", o, n) for n in ("2", "5") for o in ("exact", "merge0.9")] + [("tiny-dino", "exact", "2")]
    for r in rows:
        assert float(r["seconds"]) > 0 and float(r["peak_mib"]) >= 0
    by = {(r["option"], r["frames"]): r for r in rows if r["model"] == "tiny"}
    for n in ("2", "5"):
        e = by[("exact", n)]
        assert float(e["absrel"]) == 0.0 and float(e["auc30"]) == 100.0 and float(e["solved_auc30"]) == 100.0
        assert 0.0 <= float(e["solved_true_auc30"]) <= 100.0  # the solved cameras against the scenes' own
        assert float(by[("merge0.9", n)]["absrel"]) > 0.0 and float(by[("merge0.9", n)]["chamfer_rel"]) > 0.0
    assert by[("merge0.9", "5")]["size"] == "84x56"  # the first scene's size (W x H)
    assert rows[-1]["absrel"] == "" and float(rows[-1]["speedup"]) > 0
    page = md.read_text()
    assert "test CPU" in page and "solved vs truth" in page and "| tiny | merge0.9 | 5 |" in page and "![time against accuracy](t.png)" in page
    import argparse
    import shlex

    from distill.bench import speedup
    command = page.split("Command: `", 1)[1].split("`", 1)[0]
    assert command.startswith("distill bench speedup ")
    parser = argparse.ArgumentParser()
    speedup.add_arguments(parser)
    assert parser.parse_args(shlex.split(command)[3:]) == parser.parse_args(argv)  # the page's command makes it
    assert png.stat().st_size > 1000
    assert "merge0.9" in capsys.readouterr().out


@pytest.mark.parametrize("argv, message", [
    (["--options", "merge2"], "merge ratio"),
    (["--options", "frame9"], "frameK"),
    (["--options", "fast"], "--options 'fast'"),
    (["--data", "/nonexistent"], "--data /nonexistent"),
    (["--frames", "1"], "--frames"),
])
def test_speedup_table_bad_input_is_one_line(capsys, argv, message):
    assert main(["bench", "speedup", *argv]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and message in err[0]
