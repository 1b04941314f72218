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
