"""Issue 28, items 6-13: camera files read as written or refused by file, line and image; checkpoints, outputs and
framebuffers that do not fit are refused in one line before the work; configs have a size limit."""
import json
import os
import struct
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch
from PIL import Image

from distill.cli import main
from distill.errors import DistillError
from renderers import Camera

ROOT = Path(__file__).resolve().parents[2]
WEIGHTS = ROOT / "distill" / "assets" / "weights" / "tiny_nvs"


def _one_line(capsys, rc, *needles) -> str:
    err = capsys.readouterr().err.strip()
    assert rc == 2 and len(err.splitlines()) == 1 and "Traceback" not in err, (rc, err)
    for n in needles:
        assert n.lower() in err.lower(), (n, err)
    return err


def _photos(folder: Path, names=("0.png", "1.png"), size=(64, 48)) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(0)
    for n in names:
        Image.fromarray(rng.integers(0, 255, (size[1], size[0], 3), dtype=np.uint8)).save(folder / n)
    return folder


# ------------------------------------------------------------------------------------------ 11: config size
def test_a_huge_config_is_refused_by_its_size_at_once(tmp_path, capsys):
    from distill.config import MAX_CONFIG_BYTES, ConfigError, load_config

    big = tmp_path / "big.yaml"
    with open(big, "w") as f:  # 16 MB: a 1.5 M-item list, minutes of YAML parsing
        f.write("steps: 10\nnotes:\n")
        f.write("- 123456789\n" * 1_500_000)
    t0 = time.perf_counter()
    with pytest.raises(ConfigError, match=rf"big.yaml: 17\.\d MB.*limit of {MAX_CONFIG_BYTES >> 20} MB"):
        load_config(big)
    assert time.perf_counter() - t0 < 2
    _one_line(capsys, main(["train", str(big), f"out={tmp_path / 'run'}"]), "big.yaml", "MB", "limit")
    assert not (tmp_path / "run").exists()


# ------------------------------------------------------------------------------------------ 13: raw messages
def _dataset(root: Path, n_views: int = 3, size: int = 30) -> Path:
    from distill.data import write_scene_dataset

    g = torch.Generator().manual_seed(0)
    cams = Camera.orbit(n_views, 3.0, elevation_deg=20, fov_x_deg=60, width=size, height=size)
    write_scene_dataset(root, torch.rand(n_views, size, size, 3, generator=g), cams,
                        2.0 + torch.rand(n_views, size, size, generator=g),
                        torch.ones(n_views, size, size, dtype=torch.bool))
    return root


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    return _dataset(tmp_path_factory.mktemp("ds") / "scene_0000")


def test_export_names_a_file_in_the_way_of_the_colmap_folder(tmp_path, scene, capsys):
    out = tmp_path / "D"
    out.mkdir()
    (out / "colmap").write_text("my notes")
    rc = main(["export", str(scene), "--out", str(out), "--formats", "colmap"])
    err = _one_line(capsys, rc, str(out / "colmap"), "is a file", "move it away")
    assert "Errno" not in err
    assert (out / "colmap").read_text() == "my notes"
