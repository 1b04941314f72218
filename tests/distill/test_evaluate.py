"""Evaluation: epipolar geometry against analytic answers, TSED on real renders, and the eval table end to end."""
import math

import numpy as np
import pytest
import torch

from distill.data import make_scene, write_scene_dataset
from distill.evaluate import EvalSettings, evaluate, fundamental, symmetric_epipolar_distance, tsed
from renderers import Camera, GLRenderer


def test_fundamental_matrix_maps_projections_onto_epipolar_lines():
    g = torch.Generator().manual_seed(0)
    cams = Camera.orbit(2, 4.0, width=64, height=48)
    pts = torch.randn(30, 3, generator=g) * 0.5
    uv, _ = cams.project(pts)
    F = fundamental(cams.K[0], cams.cam_from_world[0], cams.K[1], cams.cam_from_world[1])
    sed = symmetric_epipolar_distance(F, uv[0].double().numpy(), uv[1].double().numpy())
    assert sed.max() < 1e-3
    shifted = uv[1].double().numpy() + np.array([0.0, 5.0])
    assert np.median(symmetric_epipolar_distance(F, uv[0].double().numpy(), shifted)) > 1.0


@pytest.fixture(scope="module")
def textured_path():
    proc = make_scene(2, unlit=True)
    ring = Camera.orbit(60, 3.2, elevation_deg=30, target=proc.center.tolist(), width=160, height=160)
    cams = ring[0:5]  # a short path: neighbouring cameras 6 degrees apart
    res = GLRenderer(supersample=3).render(proc.scene, cams)
    return res.rgb.permute(0, 3, 1, 2), cams


def test_tsed_accepts_true_cameras_and_rejects_wrong_ones(textured_path):
    imgs, cams = textured_path
    assert tsed(imgs, cams.K, cams.cam_from_world) == 1.0
    # cameras rolled about their optical axes by +-8 degrees in turn: the epipolar lines no longer fit
    a = math.radians(8.0)
    wrong = []
    for k in range(len(cams)):
        s = a if k % 2 else -a
        Rz = torch.tensor([[math.cos(s), -math.sin(s), 0.0], [math.sin(s), math.cos(s), 0.0], [0.0, 0.0, 1.0]])
        wrong.append(Rz @ cams.cam_from_world[k])
    assert tsed(imgs, cams.K, torch.stack(wrong)) == 0.0


def _one_scene_model(root, seed: int, views: int, **model_options):
    """A GL-rendered procedural scene written under root, and a seeded random tiny VGGTNVS."""
    from model.nvs import VGGTNVS

    proc = make_scene(seed)
    cams = proc.orbit(views, 56, 56)
    res = GLRenderer().render(proc.scene, cams)
    write_scene_dataset(root / "scene_a", res.rgb, cams, res.depth, res.mask, meta={"seed": seed, "shapes": proc.shapes})
    torch.manual_seed(0)
    return VGGTNVS("tiny", **model_options)


def test_eval_table_end_to_end(tmp_path, monkeypatch):
    from distill.evaluate import LPIPS_ABSENT
    from distill.lpips import ENV, find_weights

    model = _one_scene_model(tmp_path / "data", seed=5, views=6)
    monkeypatch.delenv(ENV, raising=False)
    table = evaluate(model, tmp_path / "data", EvalSettings(source_views=2, target_views=2, path_steps=2),
                     progress=False)
    assert set(table.rows) == {"model", "teacher", "nearest_warp"}
    for m, r in table.rows.items():
        assert math.isfinite(r["psnr"]) and 0 < r["psnr"] < 100, (m, r)
        assert -1 <= r["ssim"] <= 1
    md = table.markdown()
    assert "consistency PSNR" in md and "| LPIPS |" in md
    if find_weights() is None:  # nothing given or installed: the column says so
        assert "lpips" not in table.rows["model"] and md.endswith(LPIPS_ABSENT)
    # LPIPS from weight files on disk (seeded random ones here: the real ones are not shipped)
    g = torch.Generator().manual_seed(0)
    shapes = {0: (64, 3, 11, 11), 3: (192, 64, 5, 5), 6: (384, 192, 3, 3), 8: (256, 384, 3, 3), 10: (256, 256, 3, 3)}
    backbone = {f"features.{i}.{n}": torch.randn(s if n == "weight" else s[:1], generator=g) * 0.05
                for i, s in shapes.items() for n in ("weight", "bias")}
    linear = {f"lin{k}.model.1.weight": torch.rand(1, s[0], 1, 1, generator=g) for k, s in enumerate(shapes.values())}
    torch.save(backbone, tmp_path / "alexnet.pth")
    torch.save(linear, tmp_path / "alex.pth")
    oracle = evaluate(model, tmp_path / "data", EvalSettings(source_views=2, target_views=2, path_steps=2,
                                                            geometry="oracle",
                                                            lpips_weights=f"{tmp_path}/alexnet.pth,{tmp_path}/alex.pth"),
                      progress=False)
    assert all(r["lpips"] > 0 for r in oracle.rows.values()), oracle.rows
    assert LPIPS_ABSENT not in oracle.markdown()
    # with the true depth, the nearest source view warped agrees with the teacher where the teacher sees,
    # far better than an untrained generator does
    assert oracle.rows["nearest_warp"]["consistency_psnr"] > 20.0, oracle.rows
    assert oracle.rows["nearest_warp"]["consistency_psnr"] > oracle.rows["model"]["consistency_psnr"] + 5
    # the sources sampled by the true target depth: the teacher's picture where it sees, no TSED path
    assert oracle.rows["true_depth_warp"]["consistency_psnr"] > 25.0, oracle.rows
    assert "tsed" not in oracle.rows["true_depth_warp"]


def test_eval_command_prints_the_table_on_stdout_and_progress_on_stderr(tmp_path, capsys, monkeypatch):
    """`distill eval`: stdout holds the table alone (for pipes), stderr the bars of the scenes and of each
    scene's steps, and the note on a scene left out."""
    from distill.cli import main
    from distill.lpips import ENV

    monkeypatch.delenv(ENV, raising=False)
    model = _one_scene_model(tmp_path / "data", seed=5, views=4)
    model.save_pretrained(tmp_path / "w")
    small = make_scene(1)
    cams = small.orbit(3, 56, 56)
    res = GLRenderer().render(small.scene, cams)
    write_scene_dataset(tmp_path / "data" / "scene_b", res.rgb, cams, res.depth, res.mask)  # 3 views: too few
    assert main(["eval", "--weights", str(tmp_path / "w"), "--data", str(tmp_path / "data"), "--source-views", "2",
                 "--target-views", "2", "--geometry", "oracle"]) == 0
    cap = capsys.readouterr()
    lines = [ln for ln in cap.out.splitlines() if ln.strip()]
    assert lines[0].startswith("| method |") and all(ln.startswith("|") for ln in lines[:-1]), cap.out
    assert "eval:" not in cap.out and "it/s" not in cap.out and "scene" not in cap.out, cap.out
    assert "1 scene(s) with fewer than 4 views left out" in cap.err
    assert "eval: 100%" in cap.err and "1/1" in cap.err, cap.err[-800:]
    assert "scene_a" in cap.err and "metrics: teacher" in cap.err, cap.err[-800:]


def test_eval_table_scores_a_warp_model_before_and_after_its_blend(tmp_path):
    model = _one_scene_model(tmp_path, seed=6, views=5, nvs_warp=True)
    for geometry in ("oracle", "predicted"):
        table = evaluate(model, tmp_path, EvalSettings(source_views=2, target_views=2, path_steps=2,
                                                       geometry=geometry), progress=False)
        expected = {"model", "generator_only", "teacher", "nearest_warp"} | (
            {"true_depth_warp"} if geometry == "oracle" else set())
        assert set(table.rows) == expected
        assert sum(ln.startswith("|") for ln in table.markdown().splitlines()) == len(expected) + 2
        if geometry == "oracle":  # known cameras: sources land in the targets and the blend uses them
            assert table.rows["model"]["psnr"] != table.rows["generator_only"]["psnr"]


def test_object_masks_match_a_render_without_the_ground():
    """The object pixels (true surface above the ground plane) are where a render of the objects alone is the
    front-most surface: an independent answer from the renderer."""
    from distill.evaluate import object_masks
    from distill.data.sampling import Scene
    from renderers import Scene as RScene

    proc = make_scene(4)
    cams = proc.orbit(3, 48, 48)
    gl = GLRenderer()
    full = gl.render(proc.scene, cams)
    objects = gl.render(RScene([m for m in proc.scene.meshes if m.name != "ground"]), cams)
    truth = objects.mask & ((objects.depth - full.depth).abs() < 1e-4)
    c2w = torch.eye(4, dtype=torch.float64).repeat(3, 1, 1)
    c2w[:, :3] = cams.cam_from_world.double()
    scene = Scene("s", full.rgb.permute(0, 3, 1, 2), cams.K.double(), c2w, full.depth)
    got = object_masks(scene, [0, 1, 2])
    assert truth.any() and (got != truth).float().mean() < 0.01   # disagreement only where objects touch the ground


def test_eval_of_a_reprojection_model_with_one_source_view(tmp_path):
    """nvs_condition=reprojection: the model is given the teacher's reprojection; one source view works; the
    visible / disoccluded / object columns partition what the whole-image PSNR covers."""
    model = _one_scene_model(tmp_path, seed=5, views=6, nvs_warp=True, nvs_condition="reprojection")
    for s in (1, 2):
        for geometry in ("oracle", "predicted"):
            table = evaluate(model, tmp_path, EvalSettings(source_views=s, target_views=2, path_steps=2,
                                                           geometry=geometry), progress=False)
            r = table.rows["model"]
            assert math.isfinite(r["psnr"]) and math.isfinite(r["psnr_disoccluded"]) and math.isfinite(r["ssim"])
            assert math.isfinite(r["psnr_object"])
            if geometry == "oracle":
                assert math.isfinite(r["psnr_visible"]) and math.isfinite(r["consistency_psnr"])
                # teacher: its own pixels where it is valid, black elsewhere -> visible far above disoccluded
                t = table.rows["teacher"]
                assert t["psnr_visible"] > t["psnr_disoccluded"] + 5
            if s == 1:
                assert "tsed" not in r  # one source: no path between sources to judge
    assert "disoccluded" in table.markdown() and "objects" in table.markdown()


def test_eval_mixed_geometries_use_one_of_each(tmp_path):
    """`depth` (the model's depth in the dataset's cameras) and `cameras` (the dataset's depth in the model's
    cameras) run every method; a name outside GEOMETRIES is refused."""
    from distill.errors import DistillError

    model = _one_scene_model(tmp_path, seed=5, views=6, nvs_warp=True, nvs_condition="reprojection")
    teacher = {}
    for geometry in ("oracle", "predicted", "depth", "cameras"):
        table = evaluate(model, tmp_path, EvalSettings(source_views=2, target_views=2, path_steps=2,
                                                       geometry=geometry), progress=False)
        assert all(math.isfinite(table.rows[m]["psnr"]) for m in ("model", "teacher", "nearest_warp"))
        teacher[geometry] = table.rows["teacher"]["psnr"]
    # the model's depth in the dataset's cameras: a teacher of its own (this untrained model's cameras put both the
    # predicted and the `cameras` teacher outside the targets' views, so those two cannot be told apart here)
    assert len({round(teacher[g], 4) for g in ("oracle", "predicted", "depth")}) == 3, teacher
    with pytest.raises(DistillError, match="geometry"):
        evaluate(model, tmp_path, EvalSettings(geometry="truth"), progress=False)


def test_target_frame_scaled_puts_the_targets_at_the_scale_of_the_geometry_cameras(tmp_path):
    """frame_scale recovers a known scale between two camera sets; with the dataset's own cameras (geometry
    "depth") the scaled frame is the data's (scale 1, the same table); with the model's cameras every scene
    records its scale; an unknown frame is refused."""
    from distill.errors import DistillError
    from distill.evaluate import frame_scale

    cams = Camera.orbit(5, 3.0, elevation_deg=25, width=32, height=32)
    E = cams.cam_from_world.double()
    E4 = torch.eye(4, dtype=torch.float64).repeat(5, 1, 1)
    E4[:, :3] = E
    E = (E4 @ torch.linalg.inv(E4[0]))[:, :3]                     # the first camera is the world
    small = E.clone()
    small[:, :, 3] /= 1.37                                          # the same cameras in a frame 1.37 x smaller
    assert frame_scale(small, E) == pytest.approx(1.37, rel=1e-9)
    assert frame_scale(E[:1].repeat(5, 1, 1), E) == 1.0            # every centre at the first: undetermined
    model = _one_scene_model(tmp_path, seed=5, views=6, nvs_warp=True, nvs_condition="reprojection")
    base = dict(source_views=2, target_views=2, path_steps=2)
    data = evaluate(model, tmp_path, EvalSettings(geometry="depth", **base), progress=False)
    scaled = evaluate(model, tmp_path, EvalSettings(geometry="depth", target_frame="scaled", **base), progress=False)
    assert scaled.frame_scales == [pytest.approx(1.0, abs=1e-6)]
    assert scaled.rows["model"]["psnr"] == pytest.approx(data.rows["model"]["psnr"], abs=1e-3)
    own = evaluate(model, tmp_path, EvalSettings(geometry="predicted", target_frame="scaled", **base), progress=False)
    assert len(own.frame_scales) == 1 and own.frame_scales[0] > 0
    assert math.isfinite(own.rows["model"]["psnr"])
    with pytest.raises(DistillError, match="target_frame"):
        evaluate(model, tmp_path, EvalSettings(target_frame="world"), progress=False)
