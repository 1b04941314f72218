"""distill train-match: the match head trains on exact correspondences, resumes exactly, never writes into a
folder it did not make; the shipped head is found beside the shipped weights and evaluated by TAP-Vid's δ."""
import json

import pytest
import torch

from distill.cli import main
from distill.data import write_scene_dataset
from renderers import Camera


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    from renderers import GLRenderer

    from distill._synthetic import box_over_ground

    root = tmp_path_factory.mktemp("match") / "ds"
    cams = Camera.orbit(36, 4.5, elevation_deg=35.0, target=(0.0, 0.0, 0.5), fov_x_deg=55.0, width=56,
                        height=56)[[0, 1, 2, 3]]
    res = GLRenderer().render(box_over_ground(texture_size=64), cams)
    write_scene_dataset(root / "scene_0000", res.rgb, cams, res.depth, res.mask)
    return root


def test_train_match_trains_resumes_and_refuses_a_foreign_folder(dataset, tmp_path, capsys):
    out = tmp_path / "run"
    args = ["train-match", "--data", str(dataset), "--out", str(out), "--views", "2", "--pairs", "1",
            "--queries", "32", "--log-every", "1", "--save-every", "2", "--no-progress"]
    assert main(args + ["--steps", "2"]) == 0
    log = [json.loads(x) for x in (out / "log.jsonl").read_text().splitlines()]
    assert [r["step"] for r in log] == [1, 2] and all(r["loss"] > 0 for r in log)
    assert (out / "match_head.safetensors").is_file() and (out / "match_head.json").is_file()
    assert main(args + ["--steps", "4", "--resume"]) == 0
    assert [json.loads(x)["step"] for x in (out / "log.jsonl").read_text().splitlines()] == [1, 2, 3, 4]
    # stopped at step 3 of a 4-step schedule, then resumed: the same as the 4 steps in one go
    stopped = tmp_path / "stopped"
    assert main([a if a != str(out) else str(stopped) for a in args] + ["--steps", "4", "--stop-at", "3"]) == 0
    assert [json.loads(x)["step"] for x in (stopped / "log.jsonl").read_text().splitlines()] == [1, 2, 3]
    assert main([a if a != str(out) else str(stopped) for a in args] + ["--steps", "4", "--resume"]) == 0
    # resumed == trained in one go (the same draws, the same updates)
    one = tmp_path / "one"
    assert main([a if a != str(out) else str(one) for a in args] + ["--steps", "4"]) == 0
    from safetensors.torch import load_file
    a, b = load_file(str(out / "match_head.safetensors")), load_file(str(one / "match_head.safetensors"))
    assert all(torch.equal(a[k], b[k]) for k in a)
    c = load_file(str(stopped / "match_head.safetensors"))
    assert all(torch.equal(a[k], c[k]) for k in a)
    capsys.readouterr()
    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "settings.json").write_text("my notes")
    assert main(args[:4] + [str(mine)] + args[5:] + ["--steps", "1"]) == 2
    assert (mine / "settings.json").read_text() == "my notes"
    assert len(capsys.readouterr().err.strip().splitlines()) == 1


def test_the_shipped_match_head_is_found_and_scores_its_tracks(dataset):
    from model.nvs import VGGTNVS

    from distill.correspondence import evaluate_matches, find_matcher
    from distill.weights import from_pretrained, shipped_weights

    weights = shipped_weights()[0]
    model = from_pretrained(VGGTNVS, weights)
    head = find_matcher(model, weights)
    assert head is not None and 0.001 < float(head.temperature.detach()) < 1.0
    tab = evaluate_matches(model, head, dataset, views=4, step=4, sift=True, progress=False)
    learned, sift = tab.rows.values()
    assert tab.pairs == 12 and learned["points"] > 100
    assert 0 <= learned["d1"] <= learned["d2"] <= learned["d4"] <= learned["d8"] <= 100
    assert 0 <= learned["vis_acc"] <= 100 and "< 2 px" in tab.markdown()
    assert sift["points"] >= 0


def test_bench_solver_prints_each_stage_and_the_cameras(dataset, capsys):
    assert main(["bench", "solver", "--data", str(dataset), "--scenes", "1", "--views", "4", "--repeats", "1",
                 "--render-refine"]) == 0
    out = capsys.readouterr().out
    for row in ("| descriptors |", "| match |", "| pnp |", "| solver (match .. ba) |", "| head |", "| solved |",
                "| render refine (optional", "| render refined |"):
        assert row in out, out
    assert "torch thread(s)" in out


def test_solve_geometry_on_black_frames_warns_and_never_gives_nan_cameras():
    from model.nvs import VGGTNVS

    from distill import pipeline as pl
    from distill.camera_solver import solve_geometry, trust_warnings
    from distill.correspondence import find_matcher
    from distill.geometry import GeometrySource
    from distill.weights import from_pretrained, shipped_weights

    weights = shipped_weights()[0]
    model = from_pretrained(VGGTNVS, weights)
    images = torch.zeros(3, 3, 56, 56)
    src = GeometrySource.from_vggt(pl.predict(model, images), images)
    out, sol = solve_geometry(model, find_matcher(model, weights), src)
    assert torch.isfinite(out.cameras.cam_from_world).all() and torch.isfinite(out.cameras.K).all()
    assert any("carry no texture" in w for w in trust_warnings(sol))
    one, sol1 = solve_geometry(model, find_matcher(model, weights), GeometrySource.from_vggt(
        pl.predict(model, images[:1]), images[:1]))
    assert sol1.source == ["reference"] and "one view" in sol1.warnings[0]


def test_train_match_init_fine_tunes_a_saved_head_and_refuses_another_shape(dataset, tmp_path, capsys):
    from safetensors.torch import load_file

    args = ["train-match", "--data", str(dataset), "--views", "2", "--pairs", "1", "--queries", "32",
            "--log-every", "1", "--no-progress", "--steps", "1", "--lr", "1e-12"]
    first, second = tmp_path / "first", tmp_path / "second"
    assert main(args + ["--out", str(first), "--seed", "3"]) == 0
    assert main(args + ["--out", str(second), "--seed", "4", "--init", str(first)]) == 0
    a, b = load_file(str(first / "match_head.safetensors")), load_file(str(second / "match_head.safetensors"))
    # a learning rate of 1e-12 leaves the started-from weights as they were (to float16 on disk)
    assert all(torch.equal(a[k], b[k]) for k in a)
    fresh = tmp_path / "fresh"
    assert main(args + ["--out", str(fresh), "--seed", "4"]) == 0
    c = load_file(str(fresh / "match_head.safetensors"))
    assert any(not torch.equal(a[k], c[k]) for k in a)
    capsys.readouterr()
    assert main(args + ["--out", str(tmp_path / "other"), "--dim", "16", "--init", str(first)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--dim 32" in err[0] and not (tmp_path / "other").exists()


def test_photometric_augment_is_seeded_bounded_per_view_and_a_no_op_at_zero():
    from distill.train_match import photometric_augment

    g = torch.Generator().manual_seed(0)
    images = torch.rand(4, 3, 20, 24, generator=g)
    assert photometric_augment(images, 0.0, torch.Generator().manual_seed(1)) is images
    a = photometric_augment(images, 1.0, torch.Generator().manual_seed(1))
    b = photometric_augment(images, 1.0, torch.Generator().manual_seed(1))
    c = photometric_augment(images, 1.0, torch.Generator().manual_seed(2))
    assert a.shape == images.shape and torch.equal(a, b) and not torch.equal(a, c)
    assert a.min() >= 0 and a.max() <= 1
    # flat grey views: no blur or contrast can change them, so their mean is the gamma and gains' alone, within
    # their bounds (0.5 ** exp(±0.3) * exp(±0.35) * exp(±0.06)); the tone is one for all the views of a sample,
    # and another sample draws another
    import math
    flat = torch.full((6, 3, 16, 16), 0.5)
    lo, hi = 0.5 ** math.exp(0.3) * math.exp(-0.41), 0.5 ** math.exp(-0.3) * math.exp(0.41)
    means = []
    for seed in range(4):
        m = photometric_augment(flat, 1.0, torch.Generator().manual_seed(seed)).mean(dim=(1, 2, 3))
        assert ((m > lo - 0.01) & (m < hi + 0.01)).all() and float(m.max() - m.min()) < 0.01
        means.append(float(m.mean()))
    assert max(means) - min(means) > 0.05
    # the blur keeps a step edge's sides and spreads it over at most 2 px either way
    step = torch.zeros(1, 3, 8, 16)
    step[..., 8:] = 1.0
    quiet = photometric_augment(step, 1.0, torch.Generator().manual_seed(5))
    assert (quiet[..., :5] < 0.25).all() and (quiet[..., 11:] > 0.5).all()


def test_train_match_with_augment_trains_and_refuses_a_strength_out_of_range(dataset, tmp_path, capsys):
    args = ["train-match", "--data", str(dataset), "--views", "2", "--pairs", "1", "--queries", "32",
            "--log-every", "1", "--no-progress", "--steps", "1"]
    assert main(args + ["--out", str(tmp_path / "aug"), "--augment", "1"]) == 0
    assert json.loads((tmp_path / "aug" / "settings.json").read_text())["augment"] == 1.0
    capsys.readouterr()
    assert main(args + ["--out", str(tmp_path / "bad"), "--augment", "3"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--augment" in err[0] and not (tmp_path / "bad").exists()
