"""`distill demo --quick`: every output is written, and report.html works in a real headless browser offline
(no console errors, the 3D view draws something). Also the helpers the reconstruct tests share."""
import json
import re
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np
import pytest

CHROMIUM_FLAGS = ["--headless", "--no-sandbox", "--disable-gpu", "--enable-unsafe-swiftshader", "--disable-quic",
                  "--no-first-run", "--disable-background-networking", "--disable-component-update", "--disable-sync",
                  "--enable-logging=stderr", "--v=0", "--hide-scrollbars", "--window-size=1100,900",
                  "--virtual-time-budget=10000"]
# console lines that are not page errors: the software GL driver's performance notes
BENIGN = ("GL Driver Message", "GPU stall due to ReadPixels")


def chromium() -> str:
    exe = shutil.which("chromium") or shutil.which("chromium-browser")
    if exe is None:
        pytest.skip("Debian's chromium is not installed (scripts/setup.sh installs it: `make test`)")
    return exe


def cli(*args, timeout=300):
    return subprocess.run([sys.executable, "-m", "distill.cli", *map(str, args)], capture_output=True, text=True,
                          timeout=timeout)


def assert_one_line_error(r, *needles):
    assert r.returncode == 2, (r.returncode, r.stdout[-500:], r.stderr[-2000:])
    err = r.stderr.strip()
    assert "Traceback" not in r.stderr and len(err.splitlines()) == 1, err
    for n in needles:
        assert n.lower() in err.lower(), (n, err)
    return err


def open_in_browser(page: Path) -> dict:
    """Load `page` from file:// twice (DOM dump, screenshot); return status, errors, console and the canvas crop."""
    exe = chromium()
    url = page.resolve().as_uri()
    with tempfile.TemporaryDirectory(prefix="distill-chromium-") as prof:
        dom = subprocess.run([exe, *CHROMIUM_FLAGS, f"--user-data-dir={prof}/a", "--dump-dom", url],
                             capture_output=True, text=True, timeout=120)
        shot = Path(prof) / "shot.png"
        sc = subprocess.run([exe, *CHROMIUM_FLAGS, f"--user-data-dir={prof}/b", f"--screenshot={shot}", url],
                            capture_output=True, text=True, timeout=120)
        assert dom.returncode == 0 and sc.returncode == 0, (dom.stderr[-2000:], sc.stderr[-2000:])
        from PIL import Image
        img = np.asarray(Image.open(shot).convert("RGB")).astype(np.float32)
    status = re.search(r'<div id="viewer-status"([^>]*)>([^<]*)<', dom.stdout)
    assert status, dom.stdout[:2000]
    attrs = dict(re.findall(r'data-([a-z]+)="([^"]*)"', status.group(1)))
    errors = re.search(r'<div id="page-errors">([^<]*)<', dom.stdout).group(1)
    console = [ln for ln in (dom.stderr + sc.stderr).splitlines()
               if ":CONSOLE" in ln and not any(b in ln for b in BENIGN)]
    crop = None
    if "rect" in attrs:
        x, y, w, h = map(int, attrs["rect"].split(","))
        crop = img[y:y + h, x:x + w]
    return {"state": attrs.get("state"), "text": status.group(2), "attrs": attrs, "errors": errors.strip(),
            "console": console, "canvas": crop, "dom": dom.stdout}


def assert_page_ok(page: Path) -> dict:
    res = open_in_browser(page)
    assert res["state"] == "ok", (res["state"], res["text"], res["errors"], res["console"])
    assert res["errors"] == "" and res["console"] == [], (res["errors"], res["console"])
    c = res["canvas"]
    assert c is not None and c.shape[0] > 100 and c.shape[1] > 100
    background = np.array([0x30, 0x34, 0x3a], np.float32)
    drawn = (np.abs(c - background).max(-1) > 12).mean()
    assert drawn > 0.05 and c.std() > 8, f"the 3D canvas looks blank: {drawn:.3f} of it drawn, std {c.std():.1f}"
    assert not re.search(r'(src|href)="https?://', res["dom"]), "the page references the network"
    return res


@pytest.fixture(scope="module")
def demo(tmp_path_factory):
    out = tmp_path_factory.mktemp("demo") / "out"
    r = cli("demo", "--quick", "--out", out, "--seed", "0")
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    return out, r


def test_demo_writes_every_output(demo):
    out, r = demo
    for name in ("report.html", "metrics.json", "mesh.glb", "mesh.obj", "mesh.mtl", "mesh.png", "points.ply",
                 "colmap/cameras.txt", "colmap/images.txt", "colmap/points3D.txt", "transforms.json",
                 "flythrough.gif", "novel_strip.png"):
        assert (out / name).is_file() and (out / name).stat().st_size > 0, name
    assert not list(out.parent.glob(".out.tmp-*")), "the temporary folder was left behind"
    m = json.loads((out / "metrics.json").read_text())
    assert m["geometry"] in ("oracle", "vggt") and m["quick"] is True
    assert m["plan"]["backend"] == "mitsuba", m["plan"]  # an area light: the planner cannot pick GL
    assert m["novel_views_source"] in ("teacher_reprojection", "vggtnvs")
    assert m["reprojection_psnr_db_mean"] > 20, m["source_views"]
    assert len(m["novel_vs_ground_truth"]) == 2
    import imageio.v3 as iio
    import trimesh
    assert iio.improps(out / "flythrough.gif").shape[0] == 8
    glb = trimesh.load(out / "mesh.glb", force="mesh")
    assert len(glb.faces) == m["mesh_faces"]
    assert "[1/" in r.stdout and "report.html" in r.stdout  # progress and where the page is
    if m["geometry"] == "oracle":
        assert "oracle" in r.stdout


def test_demo_report_in_headless_chromium(demo):
    out, _ = demo
    res = assert_page_ok(out / "report.html")
    assert int(res["attrs"]["triangles"]) > 100


def test_demo_refuses_existing_output(tmp_path):
    (tmp_path / "d").mkdir()
    assert_one_line_error(cli("demo", "--out", tmp_path / "d"), "--overwrite")


def test_demo_bad_options_one_line():
    assert_one_line_error(cli("demo", "--size", "100", "--out", "/nonexistent/never"), "--size")
    assert_one_line_error(cli("demo", "--device", "cuda:7", "--out", "/nonexistent/never"), "--device")


def test_help_has_examples():
    for cmd in ("demo", "reconstruct"):
        r = cli(cmd, "--help")
        assert r.returncode == 0 and "Example" in r.stdout and "--seed" in r.stdout and "--overwrite" in r.stdout
