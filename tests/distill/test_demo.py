"""`distill demo --quick`: every output is written, and report.html works in a real headless browser offline
(no console errors, the 3D view draws something). Also the helpers the reconstruct tests share."""
import json
import os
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
                  "--enable-logging=stderr", "--v=0", "--hide-scrollbars", "--window-size=1100,900"]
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


def _fds_3_4(read_end: int, write_end: int) -> None:
    """In the child: the browser reads commands from fd 3 and writes replies to fd 4."""
    import fcntl
    a, b = fcntl.fcntl(read_end, fcntl.F_DUPFD, 10), fcntl.fcntl(write_end, fcntl.F_DUPFD, 10)
    os.dup2(a, 3)
    os.dup2(b, 4)


class DevTools:
    """Chromium driven over --remote-debugging-pipe (fd 3 in, fd 4 out, NUL-separated JSON messages)."""

    def __init__(self, exe: str, profile: str, url: str):
        to_browser_r, self._w = os.pipe()
        self._r, from_browser_w = os.pipe()
        self.proc = subprocess.Popen([exe, *CHROMIUM_FLAGS, f"--user-data-dir={profile}", "--remote-debugging-pipe",
                                      "about:blank"], stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
                                     stderr=subprocess.PIPE, pass_fds=(3, 4),
                                     preexec_fn=lambda: _fds_3_4(to_browser_r, from_browser_w))
        os.close(to_browser_r)
        os.close(from_browser_w)
        self._buf, self._id, self.events = b"", 0, []
        page = next(t for t in self.call("Target.getTargets")["targetInfos"] if t["type"] == "page")
        self.session = self.call("Target.attachToTarget", targetId=page["targetId"], flatten=True)["sessionId"]
        for domain in ("Runtime", "Log", "Page"):
            self.call(f"{domain}.enable", session=True)
        self.call("Page.navigate", session=True, url=url)

    def call(self, method, session=False, **params):
        self._id += 1
        msg = {"id": self._id, "method": method, "params": params}
        if session:
            msg["sessionId"] = self.session
        os.write(self._w, json.dumps(msg).encode() + b"\0")
        while True:
            while b"\0" not in self._buf:
                chunk = os.read(self._r, 1 << 20)
                if not chunk:
                    raise RuntimeError("chromium closed the DevTools pipe")
                self._buf += chunk
            raw, self._buf = self._buf.split(b"\0", 1)
            reply = json.loads(raw)
            if reply.get("id") == self._id:
                if "error" in reply:
                    raise RuntimeError(f"{method}: {reply['error']}")
                return reply["result"]
            self.events.append(reply)

    def evaluate(self, expr: str):
        return self.call("Runtime.evaluate", session=True, expression=expr, returnByValue=True)["result"].get("value")

    def close(self) -> str:
        try:
            self.call("Browser.close")
        except RuntimeError:
            pass
        try:
            _, err = self.proc.communicate(timeout=30)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            _, err = self.proc.communicate()
        os.close(self._w)
        os.close(self._r)
        return err.decode(errors="replace")


def open_in_browser(page: Path, timeout: float = 90.0) -> dict:
    """Load `page` from file:// in headless chromium, wait until the 3D view reports ok or error, then read the
    page's status, script errors, console messages and a screenshot of the canvas."""
    import base64
    import io
    import time

    from PIL import Image

    exe = chromium()
    with tempfile.TemporaryDirectory(prefix="distill-chromium-") as prof:
        dt = DevTools(exe, prof, page.resolve().as_uri())
        try:
            t0 = time.monotonic()
            state = None
            while time.monotonic() - t0 < timeout:
                state = dt.evaluate("(document.getElementById('viewer-status') || {dataset: {}}).dataset.state")
                if state in ("ok", "error"):
                    break
                time.sleep(0.25)
            attrs = dt.evaluate("Object.assign({}, document.getElementById('viewer-status').dataset)") or {}
            text = dt.evaluate("document.getElementById('viewer-status').textContent")
            errors = dt.evaluate("document.getElementById('page-errors').textContent")
            dom = dt.evaluate("document.documentElement.outerHTML")
            png = base64.b64decode(dt.call("Page.captureScreenshot", session=True, format="png")["data"])
        finally:
            stderr = dt.close()
    img = np.asarray(Image.open(io.BytesIO(png)).convert("RGB")).astype(np.float32)
    console = []
    for ev in dt.events:
        m, p = ev.get("method"), ev.get("params", {})
        if m == "Runtime.exceptionThrown":
            console.append(json.dumps(p.get("exceptionDetails", {}))[:300])
        elif m == "Runtime.consoleAPICalled" and p.get("type") in ("error", "warning", "assert"):
            console.append(" ".join(str(a.get("value", a.get("description", ""))) for a in p.get("args", [])))
        elif m == "Log.entryAdded" and p.get("entry", {}).get("level") in ("error", "warning"):
            console.append(p["entry"].get("text", ""))
    console = [c for c in console if not any(b in c for b in BENIGN)]
    crop = None
    if "rect" in attrs:
        x, y, w, h = map(int, attrs["rect"].split(","))
        crop = img[y:y + h, x:x + w]
    return {"state": attrs.get("state"), "text": text, "attrs": attrs, "errors": (errors or "").strip(),
            "console": console, "canvas": crop, "dom": dom or "", "stderr": stderr}


_LAYOUT_JS = """(() => {
  const de = document.documentElement, canvas = document.getElementById('viewer');
  const rows = [...document.querySelectorAll('.camera-row')].map(r =>
      [...r.children].map(f => { const b = f.getBoundingClientRect(); return [b.left, b.top, b.width]; }));
  const imgs = [...document.images].map(i => [i.getAttribute('src').slice(0, 40), i.complete, i.naturalWidth]);
  const plots = [...document.querySelectorAll('figure.plot img')].map(i => i.naturalWidth);
  const c = canvas ? canvas.getBoundingClientRect() : null;
  return {inner: window.innerWidth, scroll: de.scrollWidth, height: de.scrollHeight,
          canvas: c ? [c.left, c.width, c.height] : null, rows, imgs, plots};
})()"""


def layouts(page: Path, widths=(1400, 390), timeout: float = 90.0, max_height: int = 8000) -> dict:
    """Load `page` once in headless chromium, then for each viewport width (DevTools device metrics, mobile below
    600 px): the page's layout (document scroll width, the 3D canvas's box, every image's natural width, the
    boxes of the per-camera rows' figures) and a full-page PNG screenshot."""
    import base64
    import time

    exe = chromium()
    found = {}
    with tempfile.TemporaryDirectory(prefix="distill-chromium-") as prof:
        dt = DevTools(exe, prof, page.resolve().as_uri())
        try:
            t0 = time.monotonic()
            while time.monotonic() - t0 < timeout:
                state = dt.evaluate("(document.getElementById('viewer-status') || {dataset: {}}).dataset.state")
                if state in ("ok", "error") and dt.evaluate("[...document.images].every(i => i.complete)"):
                    break
                time.sleep(0.25)
            for w in widths:
                dt.call("Emulation.setDeviceMetricsOverride", session=True, width=w, height=900,
                        deviceScaleFactor=1, mobile=w < 600)
                dt.evaluate("new Promise(r => requestAnimationFrame(() => requestAnimationFrame(r)))")
                time.sleep(0.3)
                lay = dt.evaluate(_LAYOUT_JS)
                full = dt.call("Page.getLayoutMetrics", session=True)["cssContentSize"]
                shot = dt.call("Page.captureScreenshot", session=True, format="png", captureBeyondViewport=True,
                               clip={"x": 0, "y": 0, "width": w, "height": min(full["height"], max_height), "scale": 1})
                found[w] = {**lay, "png": base64.b64decode(shot["data"])}
        finally:
            dt.close()
    return found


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
    assert not list(out.parent.glob(".out.distill-*")), "the temporary folder was left behind"
    m = json.loads((out / "metrics.json").read_text())
    assert m["geometry"] in ("oracle", "vggt") and m["quick"] is True
    assert m["plan"]["backend"] == "mitsuba", m["plan"]  # an area light: the planner cannot pick GL
    assert m["novel_views_source"] in ("teacher_reprojection", "vggtnvs")
    # the default geometry is the model's depth in the rig's cameras: its bake agrees with its own views less well
    # than the truth's would, but far above a random texture
    assert m["reprojection_psnr_db_mean"] > (20 if m["geometry"] == "oracle" else 12), m["source_views"]
    assert len(m["novel_vs_ground_truth"]) == 2
    import imageio.v3 as iio
    import trimesh
    assert iio.improps(out / "flythrough.gif").shape[0] == 8
    glb = trimesh.load(out / "mesh.glb", force="mesh")
    assert len(glb.faces) == m["mesh_faces"]
    assert "[1/" in r.stdout and "report.html" in r.stdout  # progress and where the page is
    assert_steady_counter(r.stdout, "demo")
    if m["geometry"] == "oracle":
        assert "oracle" in r.stdout
    else:  # the oracle is never the default; what the default is is said
        assert "the model's depth in the rig's known cameras" in r.stdout


def assert_steady_counter(stdout: str, command: str) -> None:
    """Every `command [i/n] stage ...` line has the same n, and the stages count 1..n without a gap."""
    import re
    found = [(int(i), int(n)) for i, n in re.findall(rf"^{command} \[(\d+)/(\d+)\] .* \.\.\.$", stdout, re.M)]
    totals = {n for _, n in found}
    assert len(totals) == 1, f"the stage total changed during the run: {found}"
    assert [i for i, _ in found] == list(range(1, totals.pop() + 1)), found


def test_demo_report_in_headless_chromium(demo):
    out, _ = demo
    res = assert_page_ok(out / "report.html")
    assert int(res["attrs"]["triangles"]) > 100


def test_demo_report_headline_and_held_out_rows(demo):
    """The headline leads with the generated views against truth, labels the teacher's and the self-consistency
    numbers; each camera with truth has a row generated | teacher | truth | error | depth under the same index
    the strip uses, the heatmaps with their colour bars; the per-view PSNR plot is inlined."""
    out, _ = demo
    m = json.loads((out / "metrics.json").read_text())
    page = (out / "report.html").read_text()
    labels = re.findall(r'<div class="kv"><span>([^<]*)</span>', page)
    numbers = [k for k in labels if k.startswith(("generated", "teacher", "self-consistency"))]
    if m["novel_views_source"] == "vggtnvs":
        assert labels[0] == "generated vs truth (whole image)", labels
        assert numbers[:3] == [k for k in numbers if k.startswith("generated")], labels
        assert "self-consistency: generated vs teacher (teacher&#x27;s valid px)" in labels
        assert len(m["novel_consistency_psnr_db_per_view"]) == 8
    assert any(k.startswith("teacher&#x27;s") for k in numbers), labels
    assert "self-consistency: bake vs its own source views" in labels
    truth = [r["novel_view"] for r in m["novel_vs_ground_truth"]]
    strip = page.split("<h2>Novel views</h2>")[1].split("<h2>")[0]
    for j in truth:
        assert f"camera {j} ★" in strip, (j, strip[:500])
        row = page.split(f"<h3>camera {j}</h3>")[1].split("<h3>")[0].split("<h2>")[0]
        srcs = re.findall(r'<img src="([^"]+)"', row)
        want = [f"views/teacher_novel_{j:03d}.png", f"views/truth_{j:03d}.png", f"views/error_{j:03d}.png",
                f"views/depth_novel_{j:03d}.png"]
        if m["novel_views_source"] == "vggtnvs":
            want.insert(0, f"views/novel_{j:03d}.png")
        assert srcs == want, srcs
        assert row.count('class="bar" src="views/colorbar_error.png"') == 1
        assert row.count('class="bar" src="views/colorbar_depth.png"') == 1
        # the heatmap is |shown - truth| on the colour bar's fixed scale: black where they agree, bright where not
        from PIL import Image
        from distill.figures import ERROR_MAX
        shown = np.asarray(Image.open(out / want[0]), np.float32) / 255
        gt = np.asarray(Image.open(out / want[-3]), np.float32) / 255
        err = np.abs(shown - gt).mean(-1)
        heat = np.asarray(Image.open(out / want[-2]).convert("L"), np.float32)
        assert np.corrcoef(np.minimum(err, ERROR_MAX).ravel(), heat.ravel())[0, 1] > 0.9
    assert page.count('<figure class="plot"><picture><source media="(max-width: 600px)" '
                      'srcset="data:image/png;base64,') == 1


def test_strip_shows_every_camera_with_truth():
    from distill.pipeline import strip_indices
    assert strip_indices(8, [0, 7]) == list(range(8))
    pick = strip_indices(24, [0, 8, 15, 23])  # demo's defaults: the spaced eight miss 8 and 15
    assert {0, 8, 15, 23} <= set(pick) and len(pick) == 10 and pick == sorted(pick)
    assert strip_indices(3) == [0, 1, 2]


def test_demo_report_fits_narrow_and_wide_screens(demo):
    """At 390 px nothing scrolls sideways, the 3D canvas fits and every image loads; at 1400 px each held-out
    camera's row sits on one line; both screenshots show a page (not one colour)."""
    import io

    from PIL import Image

    out, _ = demo
    found = layouts(out / "report.html", widths=(1400, 390))
    for w, lay in found.items():
        assert lay["inner"] == w, f"the page is wider than the {w} px screen: the viewport grew to {lay['inner']}"
        bad = [i for i in lay["imgs"] if not (i[1] and i[2] > 0)]
        assert not bad and len(lay["imgs"]) > 10, bad
        shot = np.asarray(Image.open(io.BytesIO(lay["png"])).convert("RGB"), np.float32)
        assert shot.shape[1] == w and shot.shape[0] > 900 and shot.std() > 20, (shot.shape, shot.std())
        assert lay["rows"], "no per-camera rows"
    narrow, wide = found[390], found[1400]
    assert narrow["scroll"] <= narrow["inner"], f"the page scrolls sideways at 390 px: {narrow['scroll']}"
    left, width, height = narrow["canvas"]
    assert left >= 0 and left + width <= 390 and width > 300 and height > 150, narrow["canvas"]
    assert wide["canvas"][1] == 720
    for row in wide["rows"]:  # side by side: one top, lefts increasing
        assert len({round(top) for _, top, _ in row}) == 1 and [x for x, _, _ in row] == sorted(
            x for x, _, _ in row), row
    assert any(len({round(top) for _, top, _ in row}) > 1 for row in narrow["rows"])  # and they wrap when narrow
    # the PSNR plot: drawn for the screen (800 px wide, or 400 px on a phone, not the wide one scaled to 5 px text)
    assert wide["plots"] == [800] and narrow["plots"] == [400], (wide["plots"], narrow["plots"])


def test_demo_refuses_existing_output(tmp_path):
    (tmp_path / "d").mkdir()
    assert_one_line_error(cli("demo", "--out", tmp_path / "d"), "--overwrite")


def test_demo_bad_options_one_line(tmp_path, capsys):
    from distill.cli import main
    for argv, needle in ((["demo", "--size", "100"], "--size"), (["demo", "--device", "cuda:7"], "--device"),
                         (["demo", "--geometry", "model", "--weights", str(tmp_path / "none")], "none")):
        assert main([*argv, "--out", str(tmp_path / "never")]) == 2
        err = capsys.readouterr().err.strip()
        assert len(err.splitlines()) == 1 and needle in err and "Traceback" not in err, err
    assert not (tmp_path / "never").exists()


def test_help_has_examples():
    from distill.cli import build_parser
    sub = next(a for a in build_parser()._actions if a.dest == "command")
    for cmd in ("demo", "reconstruct"):
        text = sub.choices[cmd].format_help()
        assert "Example" in text and "--seed" in text and "--overwrite" in text and "--device" in text


def test_shipped_weights_are_found(tmp_path):
    from distill.commands.demo import shipped_weights
    assert shipped_weights(tmp_path) is None
    (tmp_path / "three").mkdir()
    (tmp_path / "three" / "three.module.min.js").write_text("")
    assert shipped_weights(tmp_path) is None
    (tmp_path / "tiny_vggt.safetensors").write_bytes(b"x")
    assert shipped_weights(tmp_path) == (tmp_path / "tiny_vggt.safetensors", "tiny")
    nvs = tmp_path / "tiny_nvs"
    nvs.mkdir()
    (nvs / "config.json").write_text("{}")
    (nvs / "model.safetensors").write_bytes(b"x")
    assert shipped_weights(tmp_path) == (nvs, None)  # the generative head first
