"""distill.config, distill.data.sampling and distill.train: typed overrides, schedule, sampling, exact resume (also
after kill -9), DDP."""
import json
import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

from distill.config import ConfigError, TrainConfig, apply_override, load_config
from distill.data import load_dataset, write_scene_dataset
from distill.errors import DistillError
from distill.data import ViewSampler, load_scenes, make_sample
from distill.data.stream import SceneStream, epoch_order, list_scenes
from distill.train import lr_factor, train
from renderers import Camera

ROOT = Path(__file__).resolve().parents[2]
SIZE = 30  # cropped to 28 = 2 patches of 14


def _write_scenes(root: Path, n_scenes=2, n_views=4, depth=True, first=0) -> Path:
    for s in range(first, first + n_scenes):
        g = torch.Generator().manual_seed(s)
        cams = Camera.orbit(n_views, 3.0 + s, elevation_deg=20, start_deg=10 * s, fov_x_deg=60,
                            width=SIZE, height=SIZE)
        yy, xx = torch.meshgrid(torch.linspace(0, 1, SIZE), torch.linspace(0, 1, SIZE), indexing="ij")
        phase = torch.rand(n_views, 3, generator=g)[:, None, None] * 6
        images = 0.5 + 0.4 * torch.sin(6 * xx[None, ..., None] + 4 * yy[None, ..., None] + phase)
        d = (2.0 + s + torch.rand(n_views, SIZE, SIZE, generator=g)) if depth else None
        mask = torch.ones(n_views, SIZE, SIZE, dtype=torch.bool) if depth else None
        if depth:
            d[:, :3] = 0.0  # a strip of background
            mask[:, :3] = False
        write_scene_dataset(root / f"scene_{s:04d}", images.clamp(0, 1), cams, d, mask)
    return root


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    return _write_scenes(tmp_path_factory.mktemp("data"))


def _cfg(data, out, **over) -> TrainConfig:
    base = [f"data.path={data}", f"out={out}", "steps=4", "batch_size=2", "checkpoint_every=2", "threads=1",
            "optim.warmup_steps=2", "optim.lr=1e-3", "loss.ssim_window=5"]
    return load_config(None, base + [f"{k}={v}" for k, v in over.items()])


def _losses(out: Path) -> list:
    return [(r["step"], r["loss"]) for r in map(json.loads, (out / "metrics.jsonl").read_text().splitlines())]


def _records(out: Path) -> list:
    """Every logged number but the wall-clock time."""
    rows = map(json.loads, (out / "metrics.jsonl").read_text().splitlines())
    return [{k: v for k, v in r.items() if k != "seconds"} for r in rows]


# ------------------------------------------------------------------------------------------ config
def test_yaml_and_typed_overrides(tmp_path):
    p = tmp_path / "c.yaml"
    p.write_text("steps: 10\noptim:\n  lr: 1e-4\ndata:\n  path: somewhere\n")
    cfg = load_config(p, ["optim.warmup_steps=3", "amp=false", "loss.camera=0.5", "model.init=a=b.pt"])
    assert cfg.steps == 10 and cfg.optim.lr == 1e-4 and isinstance(cfg.optim.lr, float)
    assert cfg.optim.warmup_steps == 3 and cfg.amp is False and cfg.loss.camera == 0.5
    assert cfg.model.init == "a=b.pt"
    with pytest.raises(ConfigError, match="optim.nope"):
        load_config(p, ["optim.nope=1"])
    with pytest.raises(ConfigError, match="steps: expected int"):
        load_config(p, ["steps=__import__('os').system('false')"])  # never evaluated
    with pytest.raises(ConfigError, match="amp: expected bool"):
        load_config(p, ["amp=maybe"])
    with pytest.raises(ConfigError, match="key=value"):
        load_config(p, ["steps"])
    with pytest.raises(ConfigError, match="group"):
        apply_override(TrainConfig(), "optim=1")
    p.write_text("steps: ten\n")
    with pytest.raises(ConfigError, match="steps"):
        load_config(p)
    p.write_text("bogus: 1\n")
    with pytest.raises(ConfigError, match="bogus"):
        load_config(p)
    with pytest.raises(ConfigError, match="data.path"):
        load_config(None)
    for f in sorted((ROOT / "configs").glob("*.yaml")):
        load_config(f)  # the shipped configs parse


def test_lr_schedule():
    assert lr_factor(0, 100, 10, 0.1) == pytest.approx(0.1)
    assert lr_factor(9, 100, 10, 0.1) == pytest.approx(1.0)
    assert lr_factor(10, 100, 10, 0.1) == pytest.approx(1.0)
    assert lr_factor(55, 100, 10, 0.1) == pytest.approx(0.55)
    assert lr_factor(100, 100, 10, 0.1) == pytest.approx(0.1)
    assert all(lr_factor(s, 100, 10, 0.1) >= lr_factor(s + 1, 100, 10, 0.1) for s in range(10, 100))


# ------------------------------------------------------------------------------------------ data
def test_sampler_is_seeded_and_resumable():
    a, b = ViewSampler([4, 5], 3, seed=7), ViewSampler([4, 5], 3, seed=7)
    assert a.draw(3) == b.draw(3)
    state = a.state_dict()
    nxt = a.draw(2)
    c = ViewSampler([4, 5], 3, seed=0)
    c.load_state_dict(state)
    assert c.draw(2) == nxt and c.position == 5
    assert all(len(set(v)) == 3 for _, v in nxt)
    with pytest.raises(DistillError, match="needs 6"):
        ViewSampler([4, 5], 6, seed=0)
    # too few views: left out, not an error while another scene has enough
    d = ViewSampler([4, 5, 2], 5, seed=1)
    assert d.left_out == [0, 2] and {s for s, _ in d.draw(20)} == {1}


def test_sampler_batches_scenes_of_one_size():
    """Scenes of several sizes: every draw (a batch) holds one size; all sizes appear over draws."""
    sizes = [(28, 28), (28, 42), (28, 28), (42, 28), (28, 42)]
    s = ViewSampler([4] * 5, 2, seed=3, sizes=sizes)
    seen = set()
    for _ in range(30):
        batch = s.draw(3)
        assert len({sizes[i] for i, _ in batch}) == 1
        seen.add(sizes[batch[0][0]])
    assert seen == set(sizes)
    one = ViewSampler([4] * 3, 2, seed=3, sizes=[(28, 28)] * 3)       # one size: the draws of no sizes
    assert one.draw(5) == ViewSampler([4] * 3, 2, seed=3).draw(5)


def test_samples_are_in_the_first_camera_frame_at_vggt_scale(data):
    scenes = load_scenes(data, 14)
    assert scenes[0].images.shape == (4, 3, 28, 28)
    ds = load_dataset(data / "scene_0000")
    assert torch.allclose(scenes[0].K[:, 0, 2].float(), ds.cameras.K[:, 0, 2] - 1)
    s = make_sample(scenes[0], [2, 0, 3], source_views=2)
    assert torch.allclose(s["cam_from_world"][0], torch.eye(3, 4), atol=1e-6)
    assert s["images"].shape == (2, 3, 28, 28) and s["target_images"].shape == (1, 3, 28, 28)
    assert s["points"][s["valid"]].norm(dim=-1).mean().item() == pytest.approx(1.0, rel=1e-5)
    assert (s["depth"][~s["valid"]] == 0).all()
    # the target camera's view of the scaled world is consistent: depth z = R X + t scales with it
    raw = ds.depths[0, 5, 5] / s["depth"][1, 4, 4]
    assert float(raw) == pytest.approx(float(ds.depths[2, 5, 5] / s["depth"][0, 4, 4]), rel=1e-5)


# ------------------------------------------------------------------------------------------ training
def test_vggt_depth_training_resumes_exactly_in_process(data, tmp_path):
    over = {"model.kind": "vggt", "data.target_views": 0, "loss.depth": 1.0, "loss.camera": 1.0}
    full = train(_cfg(data, tmp_path / "full", **over), progress=False)
    assert full["step"] == 4 and (tmp_path / "full" / "model" / "model.safetensors").exists()

    from distill.train import make_objective
    cfg = _cfg(data, tmp_path / "crash", **over)
    objective, calls = make_objective(cfg), []

    def crashing(model, batch, amp):
        calls.append(1)
        if len(calls) == 3:
            raise KeyboardInterrupt  # dies in step 3, after the step-2 checkpoint
        return objective(model, batch, amp)

    with pytest.raises(KeyboardInterrupt):
        train(cfg, progress=False, objective=crashing)
    with pytest.raises(DistillError, match="--resume"):
        train(cfg, progress=False)
    train(cfg, resume=True, progress=False)
    assert _losses(tmp_path / "crash") == _losses(tmp_path / "full")
    with pytest.raises(ConfigError, match="optim.lr"):
        train(_cfg(data, tmp_path / "crash", **over, **{"optim.lr": 0.5}), resume=True, progress=False)


def test_extend_continues_a_finished_run_with_the_longer_schedule(data, tmp_path):
    """--extend: a finished 4-step run continued to 6 steps draws the same data and random numbers as a run
    planned for 6 steps (the first 4 logged losses equal the 4-step run's, the learning rate of steps 5-6 is the
    6-step schedule's); any other change, or no growth, is refused."""
    over = {"model.kind": "vggt", "data.target_views": 0, "loss.depth": 1.0, "loss.camera": 1.0,
            "log_every": 1}
    out = tmp_path / "run"
    train(_cfg(data, out, **over), progress=False)
    with pytest.raises(ConfigError, match="steps"):
        train(_cfg(data, out, **over, steps=6), resume=True, progress=False)  # plain resume refuses
    with pytest.raises(ConfigError, match="does not go past"):
        train(_cfg(data, out, **over, steps=4), extend=True, progress=False)
    with pytest.raises(ConfigError, match="optim.lr"):
        train(_cfg(data, out, **over, steps=6, **{"optim.lr": 0.5}), extend=True, progress=False)
    last = train(_cfg(data, out, **over, steps=6), extend=True, progress=False)
    assert last["step"] == 6
    rows = [json.loads(x) for x in (out / "metrics.jsonl").read_text().splitlines()]
    assert [r["step"] for r in rows] == [1, 2, 3, 4, 5, 6]
    cfg6 = _cfg(data, out, **over, steps=6)
    for r in rows[4:]:
        want = cfg6.optim.lr * lr_factor(r["step"] - 1, 6, cfg6.optim.warmup_steps, cfg6.optim.min_lr_ratio)
        assert r["lr"] == pytest.approx(want, rel=1e-6)
    assert all(math.isfinite(r["loss"]) for r in rows)
    with pytest.raises(DistillError, match="no checkpoint"):
        train(_cfg(data, tmp_path / "empty", **over, steps=6), extend=True, progress=False)


def test_depth_loss_without_depth_is_refused(tmp_path):
    root = _write_scenes(tmp_path / "nodepth", n_scenes=1, depth=False)
    with pytest.raises(DistillError, match="no depth"):
        train(_cfg(root, tmp_path / "o", steps=1), progress=False)


def _env():
    env = dict(os.environ, OMP_NUM_THREADS="1", PYTHONPATH=str(ROOT))
    env.pop("WORLD_SIZE", None)
    return env


def _write_yaml(tmp_path, data, steps):
    p = tmp_path / "c.yaml"
    p.write_text(f"steps: {steps}\nbatch_size: 2\ncheckpoint_every: 2\nthreads: 1\n"
                 f"data:\n  path: {data}\n  source_views: 2\n  target_views: 2\n"
                 "loss:\n  ssim_window: 5\noptim:\n  lr: 1.0e-3\n  warmup_steps: 2\n")
    return p


def test_stop_at_ends_early_on_the_full_schedule_and_resumes_to_the_end(data, tmp_path):
    """stop_at reproduces a run stopped by hand: the steps it ran are the full run's, lr included, and resuming it
    (stop_at=0) finishes the full run exactly."""
    over = {"model.kind": "vggt", "data.target_views": 0, "loss.depth": 1.0, "loss.camera": 1.0}
    train(_cfg(data, tmp_path / "full", **over), progress=False)
    full = _records(tmp_path / "full")
    stopped = _cfg(data, tmp_path / "stop", **over, stop_at=2)
    assert train(stopped, progress=False)["step"] == 2
    assert _records(tmp_path / "stop") == full[:2]
    assert torch.load(tmp_path / "stop" / "checkpoint.pt", weights_only=False)["step"] == 2
    train(_cfg(data, tmp_path / "stop", **over), resume=True, progress=False)
    assert _records(tmp_path / "stop") == full
    with pytest.raises(ConfigError, match="stop_at=5"):
        _cfg(data, tmp_path / "x", stop_at=5)


def test_nvs_resume_after_sigkill_matches_uninterrupted_run(data, tmp_path):
    cfg = _write_yaml(tmp_path, data, steps=7)
    cmd = lambda out, *x: [sys.executable, "-m", "distill", "train", str(cfg), f"out={out}", "--no-progress", *x]  # noqa
    full = subprocess.run(cmd(tmp_path / "full"), env=_env(), capture_output=True, text=True, timeout=300)
    assert full.returncode == 0, full.stderr
    killed = tmp_path / "killed"
    proc = subprocess.Popen(cmd(killed), env=_env(), stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    metrics = killed / "metrics.jsonl"
    deadline = time.time() + 240
    while time.time() < deadline and proc.poll() is None:
        # kill in the middle of step 4 or 5: step 3 is logged, the step-2 checkpoint exists
        if metrics.exists() and len(metrics.read_text().splitlines()) >= 3:
            break
        time.sleep(0.005)
    assert proc.poll() is None, "the run ended before it could be killed"
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    assert proc.returncode == -signal.SIGKILL
    logged = len(metrics.read_text().splitlines())
    ckpt_step = torch.load(killed / "checkpoint.pt", weights_only=True)["step"]
    assert ckpt_step < logged < 7  # steps after the checkpoint were logged and must be redone identically
    resumed = subprocess.run(cmd(killed, "--resume"), env=_env(), capture_output=True, text=True, timeout=300)
    assert resumed.returncode == 0, resumed.stderr
    a, b = _losses(tmp_path / "full"), _losses(killed)
    assert [s for s, _ in b] == list(range(1, 8))
    assert a == b  # bit for bit: floats round-trip through JSON exactly
    assert _records(tmp_path / "full") == _records(killed)  # loss terms, PSNR, grad norm and lr too


def test_ddp_two_processes_match_one_process(data, tmp_path):
    cfg = _write_yaml(tmp_path, data, steps=3)
    one = subprocess.run([sys.executable, "-m", "distill", "train", str(cfg), f"out={tmp_path / 'one'}",
                          "--no-progress"], env=_env(), capture_output=True, text=True, timeout=300)
    assert one.returncode == 0, one.stderr
    two = subprocess.run([sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node=2",
                          "-m", "distill", "train", str(cfg), f"out={tmp_path / 'two'}", "--no-progress"],
                         env=_env(), capture_output=True, text=True, timeout=300)
    assert two.returncode == 0, two.stderr[-3000:]
    for r in (one, two):  # one final line per run, from rank 0 (torchrun passes each worker's stdout through)
        assert r.stdout.count("train: step 3 loss") == 1, r.stdout
    a, b = _losses(tmp_path / "one"), _losses(tmp_path / "two")
    assert [s for s, _ in a] == [s for s, _ in b] == [1, 2, 3]
    for (_, x), (_, y) in zip(a, b):
        assert abs(x - y) <= 1e-5 * max(1.0, abs(x)), (a, b)
    from safetensors.torch import load_file
    wa, wb = (load_file(tmp_path / d / "model" / "model.safetensors") for d in ("one", "two"))
    assert max((wa[k] - wb[k]).abs().max().item() for k in wa) < 1e-4


def test_checkpoint_write_is_atomic(tmp_path, monkeypatch):
    from distill import train as T
    path = tmp_path / "checkpoint.pt"
    T.save_checkpoint(path, {"step": 1})

    def torn(obj, f):
        f.write(b"half a checkpoint")
        raise OSError("disk full")

    monkeypatch.setattr(T.torch, "save", torn)
    with pytest.raises(OSError):
        T.save_checkpoint(path, {"step": 2})
    monkeypatch.undo()
    assert torch.load(path, weights_only=True) == {"step": 1}
    assert [p.name for p in tmp_path.iterdir()] == ["checkpoint.pt"]


def test_command_line_entry_reports_errors_in_one_line(tmp_path, capsys):
    from distill.cli import main
    assert main(["train", str(tmp_path / "missing.yaml")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "config file not found" in err[0]


def test_teacher_feeds_the_consistency_terms(data, tmp_path):
    from distill import losses
    from distill.train import make_objective

    seen = {}

    def teacher(batch, out):  # a stand-in for distill.teacher: the true target view, its left half valid
        assert "pose_enc" in out and "depth" in out and not out["rgb"].requires_grad
        valid = torch.zeros(batch["target_depth"].shape, dtype=torch.bool)
        valid[..., :14] = True
        seen["ref"] = {"rgb": batch["target_images"], "valid": valid, "depth": batch["target_depth"] * 1.1}
        return seen["ref"]

    over = {"loss.consistency": 0.5, "loss.teacher_depth": 0.2, "steps": 2}
    with pytest.raises(ConfigError, match="teacher"):
        make_objective(_cfg(data, tmp_path / "x", **over))
    record = train(_cfg(data, tmp_path / "t", **over), progress=False, teacher=teacher)
    assert {"loss_consistency", "loss_teacher_depth", "consistency_psnr"} <= set(record)
    assert record["loss_teacher_depth"] > 0 and record["loss_consistency"] > 0
    ref = seen["ref"]
    depth_term = losses.depth_agreement(ref["depth"] / 1.1, ref["depth"], ref["valid"])
    assert depth_term.item() == pytest.approx(float(torch.log(torch.tensor(1.1))), rel=1e-5)


def test_a_non_finite_loss_stops_the_run_and_keeps_the_checkpoint(data, tmp_path):
    from distill.train import make_objective
    cfg = _cfg(data, tmp_path / "nan", **{"model.kind": "vggt", "data.target_views": 0, "loss.depth": 1.0})
    objective, calls = make_objective(cfg), []

    def poisoned(model, batch, amp):
        calls.append(1)
        loss, metrics = objective(model, batch, amp)
        return (loss * float("nan") if len(calls) == 3 else loss), metrics

    with pytest.raises(DistillError, match="step 3: the loss is nan"):
        train(cfg, progress=False, objective=poisoned)
    assert torch.load(tmp_path / "nan" / "checkpoint.pt", weights_only=True)["step"] == 2


def test_build_model_plumbs_init_freezing_and_checkpointing(data, tmp_path):
    from model import VGGT
    from model.nvs import VGGTNVS
    from distill.train import build_model, make_optimizer
    torch.manual_seed(3)
    VGGT("tiny", enable_track=False).save_pretrained(tmp_path / "vggt")
    cfg = _cfg(data, tmp_path / "o", **{"model.init": tmp_path / "vggt", "model.freeze_aggregator": True,
                                        "gradient_checkpointing": True})
    model = build_model(cfg)
    assert isinstance(model, VGGTNVS) and model.aggregator.gradient_checkpointing
    ref = VGGT.from_pretrained(tmp_path / "vggt").state_dict()
    assert all(torch.equal(model.state_dict()[k], v) for k, v in ref.items())
    trained = {id(p) for g in make_optimizer(model, cfg).param_groups for p in g["params"]}
    assert not any(id(p) in trained for p in model.aggregator.parameters())
    assert id(model.nvs.ray_embed.weight) in trained and id(model.nvs.camera_token) in trained
    with pytest.raises(DistillError, match="model.init"):
        build_model(_cfg(data, tmp_path / "o", **{"model.init": tmp_path / "missing"}))


def test_config_wires_the_reprojection_teacher(tmp_path):
    """loss.consistency > 0 without a teacher argument: train builds distill.teacher.ReprojectionTeacher from
    loss.teacher_geometry (the real GL teacher on a rendered scene), and the consistency terms are logged."""
    from distill.data import make_scene
    from renderers import GLRenderer

    proc = make_scene(3)
    cams = proc.orbit(4, 56, 56, start_deg=0.0)
    cams = Camera(cams.K, Camera.orbit(16, float(cams.centers[0].sub(proc.center).norm()), elevation_deg=30,
                                       target=proc.center.tolist(), width=56, height=56).cam_from_world[:4], 56, 56)
    res = GLRenderer().render(proc.scene, cams)
    write_scene_dataset(tmp_path / "d" / "scene_0000", res.rgb, cams, res.depth, res.mask)
    data = tmp_path / "d"
    over = {"loss.consistency": 0.5, "loss.teacher_geometry": "oracle", "steps": 1, "batch_size": 1,
            "data.source_views": 2, "data.target_views": 2}
    record = train(_cfg(data, tmp_path / "o", **over), progress=False)
    assert record["loss_consistency"] > 0 and math.isfinite(record["consistency_psnr"])
    with pytest.raises(ConfigError, match="teacher_geometry"):
        train(_cfg(data, tmp_path / "bad", **{"loss.consistency": 0.5, "loss.teacher_geometry": "magic"}),
              progress=False)


def test_warp_training_updates_the_blend_and_saves_a_warp_model(data, tmp_path):
    """model.warp: the model blends warped source pixels (by the data's cameras), its blend network trains, and
    the saved weights load back as an nvs_warp model whose outputs match the trained one."""
    from model.nvs import VGGTNVS
    from distill.data import collate, make_sample
    from distill.train import build_model

    cfg = _cfg(data, tmp_path / "w", **{"model.warp": True, "loss.target_depth": 0.1, "steps": 3})
    torch.manual_seed(cfg.seed)
    start = build_model(cfg).nvs.blend[0].weight.detach().clone()
    record = train(cfg, progress=False)
    assert math.isfinite(record["loss"])
    model = VGGTNVS.from_pretrained(tmp_path / "w" / "model")
    assert model.config.nvs_warp
    assert not torch.allclose(model.nvs.blend[0].weight, start)
    scene = load_scenes(data, 14)[0]
    b = collate([make_sample(scene, [0, 1, 2], 2)], torch.device("cpu"))
    with torch.no_grad():
        out = model(b["images"], target_cameras=(b["target_K"], b["target_cam_from_world"]),
                    source_cameras=(b["K"], b["cam_from_world"]))
    assert out["rgb"].shape == (1, 1, 3, 28, 28) and torch.isfinite(out["rgb"]).all()
    assert 0 < float(out["source_weight"].mean()) < 1
    with pytest.raises(ConfigError, match="warp"):
        _cfg(data, tmp_path / "v", **{"model.warp_cameras": "given"}).validate()
    # the model's own cameras half of the time: the camera head runs on those steps, and the run is seeded
    over = {"model.warp": True, "model.warp_cameras": "mixed", "steps": 4, "log_every": 1}
    runs = [train(_cfg(data, tmp_path / f"m{i}", **over), progress=False) for i in range(2)]
    assert math.isfinite(runs[0]["loss"]) and _records(tmp_path / "m0") == _records(tmp_path / "m1")


@pytest.fixture(scope="module")
def rendered(tmp_path_factory):
    """One procedural scene rendered by GL (real depth, so that the depth meshes have surfaces), 5 views of 42²."""
    from distill.data import make_scene
    from renderers import GLRenderer

    proc = make_scene(3)
    cams = Camera.orbit(12, 3.4, elevation_deg=30, target=proc.center.tolist(), width=42, height=42)[:5]
    res = GLRenderer().render(proc.scene, cams)
    root = tmp_path_factory.mktemp("rendered")
    write_scene_dataset(root / "scene_0000", res.rgb, cams, res.depth, res.mask)
    return root


def test_reprojection_training_gives_the_geometry_inference_will_have(rendered, tmp_path):
    """model.condition=reprojection: each step renders the geometry into the targets (data or the model's own,
    perturbed or not), 1 to 2 source views per step; the reprojection embedding trains, the run is seeded,
    and the saved model is a reprojection model."""
    from model.nvs import VGGTNVS

    over = {"model.warp": True, "model.condition": "reprojection", "reprojection.geometry": "mixed",
            "reprojection.predicted_share": 0.5, "reprojection.augment": 0.5, "data.min_source_views": 1,
            "loss.consistency": 0.5, "loss.teacher_geometry": "oracle", "steps": 6, "log_every": 1,
            "checkpoint_every": 3, "seed": 1, "data.source_views": 2, "data.target_views": 2}
    data = rendered
    record = train(_cfg(data, tmp_path / "r", **over), progress=False)
    assert math.isfinite(record["loss"])
    rows = _records(tmp_path / "r")
    assert {r["reprojection_predicted"] for r in rows} == {0.0, 1.0}    # both kinds of geometry were given
    assert all(0.0 <= r["reprojection_valid"] <= 1.0 for r in rows)
    assert max(r["reprojection_valid"] for r in rows if r["reprojection_predicted"] == 0.0) > 0.1
    model = VGGTNVS.from_pretrained(tmp_path / "r" / "model")
    assert model.config.nvs_condition == "reprojection"
    assert model.nvs.reprojection_embed.weight.abs().sum() > 0          # it left its zero initialisation
    # seeded: the draws of S, of the kind of geometry and of its perturbations repeat
    train(_cfg(data, tmp_path / "again", **over), progress=False)
    assert _records(tmp_path / "again") == rows
    with pytest.raises(ConfigError, match="min_source_views"):
        _cfg(data, tmp_path / "x", **{"data.min_source_views": 5})
    with pytest.raises(ConfigError, match="reprojection.geometry"):
        _cfg(data, tmp_path / "x", **{"reprojection.geometry": "truth"})


def test_solved_geometry_trains_the_generator_on_the_cameras_inference_solves(rendered, tmp_path):
    """reprojection.geometry=solved: the shipped weights' generator trains on its own depth under the cameras the
    camera solver solves from the shipped match head; only nvs.* moves (the match head reads the aggregator), and
    a config that would train the aggregator, or that names no match head, is refused."""
    from model.nvs import VGGTNVS

    shipped = ROOT / "distill" / "assets" / "weights" / "tiny_nvs"
    over = {"model.init": shipped, "model.warp": True, "model.condition": "reprojection",
            "model.patch_pos_embed": "sincos", "model.train_only": "nvs", "reprojection.geometry": "solved",
            "reprojection.predicted_share": 0.5, "data.min_source_views": 3, "data.source_views": 3,
            "data.target_views": 2, "loss.camera": 0, "loss.depth": 0, "steps": 3, "log_every": 1,
            "checkpoint_every": 3, "seed": 2, "optim.lr": 1e-3}
    train(_cfg(rendered, tmp_path / "r", **over), progress=False)
    rows = _records(tmp_path / "r")
    solved = [r for r in rows if r["reprojection_predicted"] > 0]
    assert solved and all(0.0 < r["reprojection_solved_posed"] <= 1.0 for r in solved)
    before = VGGTNVS.from_pretrained(shipped).state_dict()
    after = VGGTNVS.from_pretrained(tmp_path / "r" / "model").state_dict()
    moved = {k.split(".")[0] for k in before if not torch.equal(before[k].half(), after[k].half())}
    assert moved == {"nvs"}
    with pytest.raises(ConfigError, match="train the generator alone"):
        _cfg(rendered, tmp_path / "x", **{**over, "model.train_only": ""})
    # with the predicted teacher, a sample given the solved geometry is compared with that geometry's
    # reprojection (the input it was given); one given the data's, with the data's
    from distill.data.sampling import collate, load_scenes, make_sample
    from distill.train import _reprojection_input, build_model
    cfg = _cfg(rendered, tmp_path / "t", **{**over, "loss.teacher_geometry": "predicted", "loss.consistency": 1.0,
                                            "reprojection.predicted_share": 1.0})
    model = build_model(cfg)
    scene = load_scenes(rendered, 14)[0]
    batch = collate([make_sample(scene, [0, 1, 2, 3, 4], 3)], torch.device("cpu"))
    torch.manual_seed(0)
    _, _, rep_in, ref, info = _reprojection_input(model, batch, cfg, {})
    assert float(info["reprojection_predicted"]) == 1.0
    assert torch.equal(ref.rgb, rep_in["rgb"]) and torch.equal(ref.valid, rep_in["valid"])
    cfg.reprojection.predicted_share = 0.0
    cfg.reprojection.augment = 0.0
    _, _, rep_in, ref, info = _reprojection_input(model, batch, cfg, {})
    assert float(info["reprojection_predicted"]) == 0.0 and torch.equal(ref.rgb, rep_in["rgb"])  # the data's
    (tmp_path / "bare").mkdir()
    with pytest.raises(ConfigError, match="reprojection.match_head"):
        train(_cfg(rendered, tmp_path / "y", **{**over, "reprojection.match_head": tmp_path / "bare",
                                                 "reprojection.predicted_share": 1.0}), progress=False)


def test_source_views_per_step_are_drawn_in_range(data, tmp_path):
    from distill import train as train_module

    seen = []
    real = train_module.make_sample

    def spy(scene, views, source_views):
        seen.append((len(views), source_views))
        return real(scene, views, source_views)

    train_module.make_sample = spy
    try:
        train(_cfg(data, tmp_path / "s", **{"data.source_views": 2, "data.min_source_views": 1, "steps": 8,
                                           "data.target_views": 1}), progress=False)
    finally:
        train_module.make_sample = real
    assert {s for _, s in seen} == {1, 2} and all(n == s + 1 for n, s in seen)


# ------------------------------------------------------------------------------------------ streamed, sharded sets


def test_stream_reads_each_scene_once_per_epoch_over_ranks_and_workers(tmp_path):
    root = tmp_path / "set"
    _write_scenes(root / "shard_0000", n_scenes=3)  # a shard folder of scene folders
    _write_scenes(tmp_path / "pool", n_scenes=4, first=3)  # and a shard list naming scenes elsewhere
    (root / "shard_0001.txt").write_text("# the rest\n\n" + "".join(f"../pool/scene_{i:04d}\n" for i in range(3, 7)))
    scenes = list_scenes(root)
    every = [f"scene_{i:04d}" for i in range(7)]
    assert [p.name for p in scenes] == every

    def one_epoch(seed, workers):
        """Per rank of 2, (global position, scene) in the order its reader yields them over the first epoch."""
        seen = []
        for rank in range(2):
            reader = SceneStream(scenes, 3, seed, 14, rank=rank, world=2).reader(workers)
            seen.append([(p, sc.name, sc.images.shape[0]) for p, sc in (next(reader) for _ in range(4 - rank))])
            del reader
        return seen

    a = one_epoch(0, 2)
    assert [p for p, _, _ in a[0]] == [0, 2, 4, 6] and [p for p, _, _ in a[1]] == [1, 3, 5]
    assert sorted(n for r in a for _, n, _ in r) == every  # the whole set, no scene twice
    assert all(v == 3 for r in a for _, _, v in r)  # source + target views per sample
    assert one_epoch(0, 2) == a == one_epoch(0, 0)  # the seed fixes the order; workers do not change it
    assert one_epoch(1, 2) != a
    later = [epoch_order(7, 0, e) for e in (1, 2)]
    assert all(sorted(o) == list(range(7)) for o in later) and later[0] != later[1]
    with pytest.raises(DistillError, match=r"^\S*scene_\d{4}: 4 views but each sample needs 5 \(source_views"):
        next(SceneStream(scenes, 5, 0, 14).reader(2))  # a worker's error, one line, as the loop's would be
    (root / "shard_0002.txt").write_text("shard_0000/scene_0001\n")
    with pytest.raises(DistillError, match="already listed"):
        list_scenes(root)


def test_stream_training_is_the_same_with_workers_and_resumes_exactly(data, tmp_path):
    over = {"data.loader": "stream", "optim.min_lr_ratio": 1}  # constant rate after warmup: --extend is a resume
    train(_cfg(data, tmp_path / "a", steps=3, **over, **{"data.workers": 2}), progress=False)
    b = tmp_path / "b"
    train(_cfg(data, b, steps=2, **over), progress=False)
    train(_cfg(data, b, steps=3, **over, **{"data.workers": 2}), extend=True, progress=False)
    assert _records(tmp_path / "a") == _records(b)
    assert torch.load(b / "checkpoint.pt", weights_only=True)["sampler"] == {"position": 6}


def test_a_checkpoint_from_before_the_new_settings_resumes(data, tmp_path):
    """Settings added later (distributed.*, data.loader, data.workers) take their defaults in an older
    checkpoint's config; layout settings (strategy, workers) may change on resume, the loader may not."""
    out = tmp_path / "o"
    train(_cfg(data, out, steps=1), progress=False)
    state = torch.load(out / "checkpoint.pt", weights_only=True)
    del state["config"]["distributed"], state["config"]["data"]["loader"], state["config"]["data"]["workers"]
    torch.save(state, out / "checkpoint.pt")
    train(_cfg(data, out, steps=2, **{"distributed.strategy": "fsdp"}), extend=True, progress=False)
    assert [s for s, _ in _losses(out)] == [1, 2]
    with pytest.raises(ConfigError, match="data.loader"):
        train(_cfg(data, out, steps=3, **{"data.loader": "stream"}), extend=True, progress=False)


def test_train_only_a_head_leaves_the_rest_exactly(data, tmp_path):
    """model.train_only=camera_head with no generative loss: the nvs model trains as VGGT alone (no targets)
    and every parameter outside the camera head keeps its value bit for bit."""
    from distill.train import build_model

    over = {"model.train_only": "camera_head", "loss.photometric": 0.0, "loss.target_depth": 0.0,
            "loss.camera": 1.0, "data.target_views": 0, "steps": 3}
    cfg = _cfg(data, tmp_path / "c", **over)
    torch.manual_seed(cfg.seed)
    start = {k: v.detach().clone() for k, v in build_model(cfg).state_dict().items()}
    record = train(cfg, progress=False)
    assert math.isfinite(record["loss_camera"])
    from model.nvs import VGGTNVS
    end = VGGTNVS.from_pretrained(tmp_path / "c" / "model").state_dict()
    changed = {k for k in start if not torch.equal(start[k], end[k])}
    assert changed and all(k.startswith("camera_head.") for k in changed)
    with pytest.raises(ConfigError, match="train_only"):
        from distill.train import build_model as bm
        bm(_cfg(data, tmp_path / "x", **{**over, "model.train_only": "no_such_head"}))
    with pytest.raises(ConfigError, match="target_views"):
        _cfg(data, tmp_path / "y", **{"data.target_views": 0})


def test_patch_position_features_can_be_added_to_an_init_checkpoint(data, tmp_path):
    from model import VGGT
    from distill.train import build_model
    torch.manual_seed(4)
    VGGT("tiny", enable_track=False).save_pretrained(tmp_path / "vggt")
    cfg = _cfg(data, tmp_path / "o", **{"model.init": tmp_path / "vggt", "model.patch_pos_embed": "sincos"})
    model = build_model(cfg)
    assert model.config.patch_pos_embed == "sincos"
    assert not model.aggregator.patch_embed.position.proj.weight.any()  # zero: the checkpoint's function
    with pytest.raises(ConfigError, match="model.patch_pos_embed"):
        _cfg(data, tmp_path / "o", **{"model.patch_pos_embed": "learned"}).validate()


def test_eval_data_writes_a_held_out_geometry_curve_without_touching_training(data, tmp_path, capsys):
    """eval.data: rows at each checkpoint with the minutes of training so far (kept across --extend), the
    metrics distill.geometry_eval gives for the same weights, and training numbers identical to a run without it;
    a missing folder is refused before any work, and eval.* may change on resume."""
    from distill.commands.train import run as train_command
    from distill.geometry_eval import GeometrySettings, evaluate_geometry
    from distill.train import build_model, curve_markdown

    held_out = _write_scenes(tmp_path / "held_out", n_scenes=2, n_views=3, first=7)
    over = {"model.kind": "vggt", "data.target_views": 0, "loss.depth": 1.0, "loss.camera": 1.0}
    plain = tmp_path / "plain"
    train(_cfg(data, plain, **over), progress=False)
    out = tmp_path / "curve"
    train(_cfg(data, out, **over, **{"eval.data": held_out}), progress=False)
    assert _records(out) == _records(plain)  # the evaluation draws no random number training would have drawn
    rows = [json.loads(x) for x in (out / "curve.jsonl").read_text().splitlines()]
    assert [r["step"] for r in rows] == [2, 4] and 0 < rows[0]["minutes"] < rows[1]["minutes"]
    assert rows[0]["pairs"] == 2 * 3  # 2 scenes, the pairs i < j of 3 views each
    model = build_model(_cfg(data, out, **over, **{"model.init": out / "model"}))  # the saved final weights
    want = evaluate_geometry(model, held_out, GeometrySettings(), progress=False).rows["model"]
    for k in ("auc30", "rra15", "rta15", "absrel_frame", "delta1_frame"):
        assert rows[1][k] == pytest.approx(want[k], abs=1e-9), k
    # --extend keeps the curve and the minutes go on from the checkpoint's
    train(_cfg(data, out, **over, steps=6, **{"eval.data": held_out, "eval.every": 3}), extend=True, progress=False)
    rows = [json.loads(x) for x in (out / "curve.jsonl").read_text().splitlines()]
    assert [r["step"] for r in rows] == [2, 4, 6] and rows[2]["minutes"] > rows[1]["minutes"]
    table = curve_markdown(out / "curve.jsonl")
    assert table.splitlines()[0].startswith("| step | training min |") and len(table.splitlines()) == 2 + 3
    # the command prints one line per evaluation and the table at the end
    import argparse
    args = argparse.Namespace(config=None, overrides=[f"{k}={v}" for k, v in {
        "data.path": data, "out": tmp_path / "cli", "steps": 2, "batch_size": 2, "checkpoint_every": 2,
        "threads": 1, "loss.ssim_window": 5, "eval.data": held_out, **over}.items()],
        resume=False, overwrite=False, extend=False, no_progress=True)
    assert train_command(args) == 0
    captured = capsys.readouterr()
    assert "eval step 2" in captured.err and "AUC@30" in captured.err
    assert "held-out geometry" in captured.out and "| 2 |" in captured.out
    with pytest.raises(ConfigError, match="eval.data=.*no such folder"):
        train(_cfg(data, tmp_path / "nope", **over, **{"eval.data": tmp_path / "missing"}), progress=False)
    assert not (tmp_path / "nope").exists()
