"""scripts/solver_failures.py: its rotation, plane and support measures give the known answers, and it runs."""
import importlib.util
import math
from pathlib import Path

import numpy as np

from distill.data import make_scene, write_scene_dataset
from renderers import Camera, GLRenderer

ROOT = Path(__file__).resolve().parents[1]


def _script():
    spec = importlib.util.spec_from_file_location("solver_failures", ROOT / "scripts" / "solver_failures.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _rot(axis, deg):
    a = np.asarray(axis, float) / np.linalg.norm(axis)
    K = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    t = math.radians(deg)
    return np.eye(3) + math.sin(t) * K + (1 - math.cos(t)) * K @ K


def test_rotation_angle_and_axis_of_known_turns():
    sf = _script()
    for axis, deg in (([0, 1, 0], 90), ([1, 2, 3], 37), ([0.3, -0.9, 0.1], 180)):
        R = _rot(axis, deg)
        assert abs(sf.rotation_deg(R) - deg) < 1e-6
        a = np.asarray(axis, float) / np.linalg.norm(axis)
        assert abs(abs(float(sf.rotation_axis(R) @ a)) - 1) < 1e-6    # a half turn's axis has no sign


def test_plane_normal_of_a_ground_with_objects_on_it():
    sf = _script()
    rng = np.random.default_rng(0)
    n = np.array([0.1, 0.8, 0.6]) / np.linalg.norm([0.1, 0.8, 0.6])
    u = np.cross(n, [1, 0, 0]); u /= np.linalg.norm(u)
    v = np.cross(n, u)
    ground = rng.uniform(-1, 1, (800, 1)) * u + rng.uniform(-1, 1, (800, 1)) * v
    objects = rng.uniform(-0.3, 0.3, (200, 3)) + 0.5 * n                  # a fifth of the points off the ground
    X = np.concatenate([ground, objects]) + [0, 0, 4]
    assert abs(abs(float(sf.plane_normal(X) @ n)) - 1) < 1e-6


def test_support_counts_the_matches_a_rotation_can_explain():
    """Exact correspondences: the true rotation explains them all; a quarter turn about the view axis of the
    points' centre explains almost none, whatever its translation."""
    sf = _script()
    rng = np.random.default_rng(1)
    K = np.array([[100.0, 0, 50], [0, 100.0, 50], [0, 0, 1]])
    X = rng.uniform(-1, 1, (300, 3)) * [1, 1, 0.5] + [0, 0, 5]
    R = _rot([0.2, 1, 0.1], 15)
    t = np.array([0.3, -0.1, 0.4])
    c = X @ R.T + t
    xy = c[:, :2] / c[:, 2:] * 100 + 50
    assert sf.best_translation_support(R, xy, X, K, 1.0) == 300
    assert (sf.reprojected_px(R, t, xy, X, K) < 1e-6).all()
    wrong = R @ _rot([0, 0, 1], 90)
    assert sf.best_translation_support(wrong, xy, X, K, 1.0) < 30


def test_the_script_runs_on_a_rendered_scene(tmp_path, capsys):
    sf = _script()
    proc = make_scene(3)
    views = Camera.orbit(12, 3.4, elevation_deg=30, target=proc.center.tolist(), width=56, height=56)[:4]
    res = GLRenderer().render(proc.scene, views)
    write_scene_dataset(tmp_path / "scene_0000", res.rgb, views, res.depth, res.mask)
    assert sf.main(["--data", str(tmp_path), "--off-deg", "0", "--per-view"]) == 0
    out = capsys.readouterr().out
    assert "3 of 3 views more than 0 deg off" in out                     # every view fails a 0-degree bar
    rows = [line for line in out.splitlines() if line.startswith("| 0 |")]
    assert len(rows) == 3 and all(math.isfinite(float(r.split("|")[3])) for r in rows)
