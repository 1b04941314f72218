"""report.html: one self-contained page (images, metric tables, inlined plots, an orbitable 3D view of a GLB) that
opens offline and reads at any width (390 px phones to wide screens: images scale, tables scroll in place).

three.js (vendored under distill/assets/three, MIT) is inlined as data: URIs of an import map and the GLB as
base64, so nothing is fetched over the network or over file:// (Chrome refuses module scripts from file://).
The page reports its own state in `#viewer-status` (data-state = loading | ok | error) and collects script
errors in `#page-errors`, so a headless browser's `--dump-dom` tells whether it worked.
"""
from __future__ import annotations

import base64
import html
import json
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Sequence

THREE_VERSION = "0.170.0"
NARROW_PX = 600  # screens up to this width get the narrow layout (and plots drawn for it)
_THREE_FILES = {  # import-map specifier -> vendored file
    "three": "three.module.min.js",
    "three/addons/controls/OrbitControls.js": "OrbitControls.js",
    "three/addons/loaders/GLTFLoader.js": "GLTFLoader.js",
    "three/addons/utils/BufferGeometryUtils.js": "BufferGeometryUtils.js",
}
# relative imports cannot resolve against a data: URL; point them at the import map's names instead
_REWRITES = {"GLTFLoader.js": [("'../utils/BufferGeometryUtils.js'", "'three/addons/utils/BufferGeometryUtils.js'")]}


def _three_source(name: str) -> str:
    text = resources.files("distill").joinpath("assets", "three", name).read_text(encoding="utf-8")
    for old, new in _REWRITES.get(name, []):
        if old not in text:
            raise RuntimeError(f"distill/assets/three/{name}: expected import {old} not found (vendored file changed?)")
        text = text.replace(old, new)
    return text


def import_map() -> str:
    """The <script type="importmap"> with every three.js module as a base64 data: URI."""
    imports = {spec: "data:text/javascript;base64," + base64.b64encode(_three_source(f).encode()).decode()
               for spec, f in _THREE_FILES.items()}
    return f'<script type="importmap">{json.dumps({"imports": imports})}</script>'


def esc(x) -> str:
    return html.escape(str(x), quote=True)


def fmt(v) -> str:
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, float):
        return f"{v:.4g}" if abs(v) < 1e5 else f"{v:.3e}"
    return str(v)


@dataclass
class Report:
    """Sections of HTML appended in order; `write` puts them into one page."""

    title: str
    subtitle: str = ""
    parts: list[str] = field(default_factory=list)
    glb: bytes | None = None
    view: dict = field(default_factory=dict)   # initial 3D camera: eye [3], target [3] (optional), up [3]
    summary: dict = field(default_factory=dict)  # headline numbers, shown under the title

    def heading(self, text: str, note: str = "", level: int = 2) -> None:
        self.parts.append(f"<h{level}>{esc(text)}</h{level}>" + (f'<p class="note">{esc(note)}</p>' if note else ""))

    def paragraph(self, text: str, cls: str = "") -> None:
        self.parts.append(f'<p class="{esc(cls)}">{esc(text)}</p>')

    def table(self, rows: Sequence[dict], caption: str = "") -> None:
        """rows: dicts with the same keys (columns in the first row's order)."""
        if not rows:
            return
        cols = list(rows[0])
        head = "".join(f"<th>{esc(c)}</th>" for c in cols)
        body = "".join("<tr>" + "".join(f"<td>{esc(fmt(r.get(c, '')))}</td>" for c in cols) + "</tr>" for r in rows)
        cap = f'<p class="caption">{esc(caption)}</p>' if caption else ""  # outside: it wraps at the page width
        self.parts.append(f'{cap}<div class="scroll"><table><thead><tr>{head}</tr></thead><tbody>{body}</tbody>'
                          '</table></div>')

    def key_values(self, items: dict, caption: str = "") -> None:
        self.table([{"quantity": k, "value": v} for k, v in items.items()], caption)

    def images(self, items: Sequence[tuple], cls: str = "strip") -> None:
        """items: (relative path next to report.html, caption) or (path, caption, colour-bar path shown under it)."""
        figs = []
        for src, cap, *bar in items:
            under = f'<img class="bar" src="{esc(bar[0])}" alt="colour bar: {esc(cap)}" loading="eager">' if bar else ""
            figs.append(f'<figure><img src="{esc(src)}" alt="{esc(cap)}" loading="eager">{under}'
                        f'<figcaption>{esc(cap)}</figcaption></figure>')
        self.parts.append(f'<div class="{esc(cls)}">{"".join(figs)}</div>')

    def plot(self, png: bytes, alt: str, narrow: bytes | None = None) -> None:
        """A figure inlined as a data: URI (the page stays one file with the images next to it); `narrow`, a
        variant drawn for screens up to NARROW_PX wide, is what those screens show instead (<picture>)."""
        data = base64.b64encode(png).decode()
        img = f'<img src="data:image/png;base64,{data}" alt="{esc(alt)}">'
        if narrow is not None:
            small = base64.b64encode(narrow).decode()
            img = (f'<picture><source media="(max-width: {NARROW_PX}px)" srcset="data:image/png;base64,{small}">'
                   f'{img}</picture>')
        self.parts.append(f'<figure class="plot">{img}</figure>')

    def preformatted(self, text: str) -> None:
        self.parts.append(f"<pre>{esc(text)}</pre>")

    def files(self, names: Sequence[str]) -> None:
        self.parts.append("<ul class=files>" + "".join(f'<li><a href="{esc(n)}">{esc(n)}</a></li>' for n in names)
                          + "</ul>")

    def viewer(self, glb: bytes, view: dict | None = None, note: str = "") -> None:
        """An orbitable view of `glb` (drawn unlit: the baked texture as is)."""
        self.glb, self.view = glb, dict(view or {})
        self.parts.append(
            '<div class="viewer-wrap"><canvas id="viewer" width="720" height="440"></canvas>'
            '<div id="viewer-status" data-state="loading">3D view: loading…</div>'
            f'<p class="note">{esc(note or "drag to orbit, scroll to zoom, right-drag to pan")}</p></div>')

    def html(self) -> str:
        body = "\n".join(self.parts)
        if self.summary:
            cells = "".join(f'<div class="kv"><span>{esc(k)}</span><b>{esc(fmt(v))}</b></div>'
                            for k, v in self.summary.items())
            body = f'<div class="summary">{cells}</div>\n' + body
        viewer = ""
        if self.glb is not None:
            data = base64.b64encode(self.glb).decode()
            viewer = (import_map() + f'\n<script id="glb-data" type="application/octet-stream">{data}</script>\n'
                      f'<script id="view-data" type="application/json">{json.dumps(self.view)}</script>\n'
                      f'<script type="module">{_VIEWER_JS}</script>')
        return _PAGE.format(title=esc(self.title), subtitle=esc(self.subtitle), body=body, viewer=viewer,
                            three=THREE_VERSION, NARROW_PX=NARROW_PX)

    def write(self, path) -> Path:
        """Write the page (the caller owns atomicity: the demo and reconstruct write into a temporary folder)."""
        p = Path(path)
        p.write_text(self.html(), encoding="utf-8")
        return p


_PAGE = """<!doctype html>
<html lang="en"><head><meta charset="utf-8">
<meta name="viewport" content="width=device-width, initial-scale=1">
<title>{title}</title>
<style>
*, *::before, *::after {{ box-sizing: border-box; }}
body {{ font: 14px/1.45 system-ui, sans-serif; margin: 0 auto; max-width: 1100px; padding: 16px 24px; color: #222;
       overflow-wrap: anywhere; }}
@media (max-width: {NARROW_PX}px) {{ body {{ padding: 10px; }} }}
h1 {{ font-size: 22px; margin: 4px 0; }} h2 {{ font-size: 17px; margin: 22px 0 6px; border-bottom: 1px solid #ddd; }}
h3 {{ font-size: 14px; margin: 12px 0 4px; }}
.subtitle {{ color: #555; margin: 0 0 8px; }} .note {{ color: #666; margin: 2px 0 8px; }}
.warn {{ background: #fff4d6; border-left: 4px solid #e0a800; padding: 6px 10px; }}
.viewer-wrap canvas {{ display: block; width: 100%; max-width: 720px; height: auto; background: #30343a;
                      border-radius: 4px; touch-action: none; }}
#viewer-status {{ font-size: 12px; color: #555; }} #viewer-status[data-state=error] {{ color: #b00020; }}
#page-errors:empty {{ display: none; }} #page-errors {{ color: #b00020; white-space: pre-wrap; }}
.strip {{ display: flex; flex-wrap: wrap; gap: 6px; }} .strip figure {{ margin: 0; max-width: 100%; }}
.strip img {{ display: block; width: 120px; max-width: 100%; height: auto; image-rendering: pixelated;
             outline: 1px solid #ccc; }}
.wide img {{ width: 336px; }}
.bars img {{ width: 240px; image-rendering: auto; outline: none; }}
.strip img.bar {{ width: 100%; image-rendering: auto; outline: none; margin-top: 2px; }}
.camera-row {{ margin-bottom: 10px; }} .camera-row figure {{ width: 170px; }} .camera-row img {{ width: 100%; }}
@media (max-width: {NARROW_PX}px) {{ .camera-row figure {{ width: calc(50% - 3px); }} }}
figcaption {{ font-size: 11px; color: #555; }}
figure.plot {{ margin: 6px 0; }} figure.plot img {{ display: block; width: 100%; max-width: 800px; height: auto; }}
.summary {{ display: flex; flex-wrap: wrap; gap: 8px; margin: 8px 0; }}
.kv {{ border: 1px solid #ddd; border-radius: 4px; padding: 4px 10px; max-width: 100%; }}
.kv span {{ display: block; font-size: 11px; color: #666; }}
.scroll {{ overflow-x: auto; max-width: 100%; }}
table {{ border-collapse: collapse; margin: 2px 0 12px; }} .caption {{ font-weight: 600; margin: 6px 0 0; }}
td, th {{ border: 1px solid #ddd; padding: 2px 8px; text-align: left; font-variant-numeric: tabular-nums;
         overflow-wrap: normal; }}
th {{ background: #f4f4f4; }} pre {{ background: #f6f6f6; padding: 8px; overflow-x: auto; font-size: 12px; }}
</style>
<script>
window.__errors = [];
function __report(msg) {{
  window.__errors.push(msg);
  var box = document.getElementById('page-errors');
  if (box) box.textContent = window.__errors.join('\\n');
  var st = document.getElementById('viewer-status');
  if (st) {{ st.dataset.state = 'error'; st.textContent = '3D view: ' + msg; }}
}}
window.addEventListener('error', function (e) {{ __report('error: ' + (e.message || e.type)); }}, true);
window.addEventListener('unhandledrejection', function (e) {{ __report('unhandled rejection: ' + e.reason); }});
</script>
</head><body>
<h1>{title}</h1><p class="subtitle">{subtitle}</p>
<div id="page-errors"></div>
{body}
<p class="note">Generated by vggt-distill; 3D view by three.js {three} (MIT), inlined; the page needs no network.</p>
{viewer}
</body></html>
"""

_VIEWER_JS = r"""
import * as THREE from 'three';
import { OrbitControls } from 'three/addons/controls/OrbitControls.js';
import { GLTFLoader } from 'three/addons/loaders/GLTFLoader.js';

const status = document.getElementById('viewer-status');
const canvas = document.getElementById('viewer');
function fail(msg) { window.__report(String(msg)); }
try {
  const renderer = new THREE.WebGLRenderer({ canvas, antialias: true, preserveDrawingBuffer: true });
  renderer.setPixelRatio(1);
  renderer.setSize(canvas.width, canvas.height, false);
  const scene = new THREE.Scene();
  scene.background = new THREE.Color(0x30343a);
  const camera = new THREE.PerspectiveCamera(50, canvas.width / canvas.height, 0.001, 1000);
  const view = JSON.parse(document.getElementById('view-data').textContent || '{}');
  const b64 = document.getElementById('glb-data').textContent.trim();
  const bin = atob(b64);
  const bytes = new Uint8Array(bin.length);
  for (let i = 0; i < bin.length; i++) bytes[i] = bin.charCodeAt(i);
  new GLTFLoader().parse(bytes.buffer, '', (gltf) => {
    let triangles = 0;
    gltf.scene.traverse((o) => {
      if (!o.isMesh) return;
      const old = o.material;
      // the texture is baked radiance: show it as is (no lights), from both sides
      o.material = new THREE.MeshBasicMaterial({ map: old.map || null, vertexColors: !old.map && !!o.geometry.attributes.color,
                                                  side: THREE.DoubleSide });
      const idx = o.geometry.index;
      triangles += (idx ? idx.count : o.geometry.attributes.position.count) / 3;
    });
    scene.add(gltf.scene);
    const box = new THREE.Box3().setFromObject(gltf.scene);
    const center = view.target ? new THREE.Vector3(...view.target) : box.getCenter(new THREE.Vector3());
    const size = box.getSize(new THREE.Vector3()).length() || 1;
    camera.up.set(...(view.up || [0, -1, 0]));
    if (view.eye) camera.position.set(...view.eye); else camera.position.copy(center).add(new THREE.Vector3(0, 0, -size));
    if (camera.position.distanceTo(center) < 1e-6) camera.position.z -= size;
    camera.near = size / 1000; camera.far = size * 100; camera.updateProjectionMatrix();
    const controls = new OrbitControls(camera, canvas);
    controls.target.copy(center);
    controls.enableDamping = true;
    controls.update();
    let frames = 0;
    (function loop() {
      controls.update();
      renderer.render(scene, camera);
      if (++frames === 2) {
        status.dataset.state = window.__errors.length ? 'error' : 'ok';
        status.dataset.triangles = String(triangles);
        const r = canvas.getBoundingClientRect();
        status.dataset.rect = [r.left, r.top, r.width, r.height].map(Math.round).join(',');
        if (!window.__errors.length) status.textContent = `3D view: ${triangles} triangles (three.js r${THREE.REVISION})`;
      }
      requestAnimationFrame(loop);
    })();
  }, (err) => fail('GLB: ' + (err && err.message ? err.message : err)));
} catch (e) {
  fail(e && e.message ? e.message : e);
}
"""
