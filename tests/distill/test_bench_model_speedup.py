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
