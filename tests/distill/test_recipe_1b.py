"""configs/vggt1b_nvs.yaml: it loads as the 1B recipe, and its objective's bf16-autocast and gradient-checkpointing
paths run on the CPU and give the fp32 loss (the model shrunk to `tiny`; the 1B run itself is
scripts/recipe_1b_cpu.py, minutes and ~7 GB per process)."""
import contextlib
import sys
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT / "scripts"))
import recipe_1b_cpu as recipe  # noqa: E402

from distill.config import load_config  # noqa: E402
from distill.data import collate, load_scenes, make_sample  # noqa: E402
from distill.train import build_model, make_objective  # noqa: E402


def test_the_recipe_config_is_the_1b_head_recipe():
    cfg = load_config(recipe.CONFIG, ["data.path=/data/dl3dv_ns"])
    assert (cfg.model.config, cfg.model.kind, cfg.model.freeze_aggregator) == ("vggt-1b", "nvs", True)
    assert cfg.amp and cfg.gradient_checkpointing and cfg.model.condition == "reprojection"


def test_bf16_autocast_and_checkpointing_give_the_fp32_loss(tmp_path):
    data = recipe.write_data(tmp_path / "data")
    cfg = load_config(recipe.CONFIG, recipe.OVERRIDES + [f"data.path={data}", f"out={tmp_path}",
                                                          "model.config=tiny", "model.freeze_aggregator=false"])
    torch.manual_seed(0)
    model = build_model(cfg).train()
    batch = collate([make_sample(load_scenes(data, 14)[0], [0, 1, 2], 2)], torch.device("cpu"))
    objective = make_objective(cfg)
    losses = []
    for checkpointing, amp in ((False, contextlib.nullcontext), (True, contextlib.nullcontext),
                               (False, lambda: torch.autocast("cpu", dtype=torch.bfloat16))):
        model.aggregator.gradient_checkpointing = checkpointing
        torch.manual_seed(1)
        loss, _ = objective(model, batch, amp)
        loss.backward()
        losses.append(float(loss.detach()))
    assert losses[1] == losses[0]
    assert abs(losses[2] - losses[0]) <= recipe.BF16_TOLERANCE * abs(losses[0])


# ------------------------------------------------------------------------------------------ FSDP (the unfrozen recipe)
import json  # noqa: E402
import os  # noqa: E402
import subprocess  # noqa: E402

import pytest  # noqa: E402

from distill.train import load_checkpoint, make_optimizer  # noqa: E402

# the unfrozen recipe at the `tiny` size, 3 steps at a constant rate after warmup (so --extend is a plain resume)
FSDP_OVERRIDES = [o for o in recipe.OVERRIDES if not o.startswith(("steps=", "checkpoint_every="))] + [
    "model.config=tiny", "model.freeze_aggregator=false", "checkpoint_every=2", "optim.min_lr_ratio=1"]
FSDP_TOLERANCE = 1e-5  # relative, losses of 2 sharded processes at batch 1 each against 1 process at batch 2


def _train(data, out, steps, nproc=1, *extra):
    """`extra`: overrides (key=value) and flags (--extend)."""
    launcher = [sys.executable, "-m", "torch.distributed.run", "--standalone", f"--nproc_per_node={nproc}"] \
        if nproc > 1 else [sys.executable]
    env = dict(os.environ, OMP_NUM_THREADS="1", PYTHONPATH=str(ROOT))
    env.pop("WORLD_SIZE", None)
    proc = subprocess.run([*launcher, "-m", "distill", "train", str(recipe.CONFIG), *FSDP_OVERRIDES, f"steps={steps}",
                           f"data.path={data}", f"out={out}", *sorted(extra, key=lambda x: x.startswith("--")),
                           "--no-progress"],
                          env=env, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    return [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]


@pytest.fixture(scope="module")
def fsdp_runs(tmp_path_factory):
    """One process unsharded, and 2 processes under torchrun (gloo) with the model sharded by FSDP2, 3 steps each
    on the same global batches."""
    root = tmp_path_factory.mktemp("fsdp")
    data = recipe.write_data(root / "data")
    one = _train(data, root / "one", 3)
    two = _train(data, root / "two", 3, 2, "distributed.strategy=fsdp")
    return data, root, one, two


def test_fsdp_two_processes_match_one_unsharded_and_save_a_full_checkpoint(fsdp_runs):
    data, root, one, two = fsdp_runs
    assert [r["step"] for r in one] == [r["step"] for r in two] == [1, 2, 3]
    for a, b in zip(one, two):
        for key in ("loss", "grad_norm"):
            assert abs(a[key] - b[key]) <= FSDP_TOLERANCE * abs(a[key]), (key, one, two)
    # the sharded run's checkpoint is the unsharded layout: strict into a plain model and its optimizer
    a, b = (load_checkpoint(root / d / "checkpoint.pt") for d in ("one", "two"))
    cfg = load_config(recipe.CONFIG, FSDP_OVERRIDES + [f"data.path={data}", f"out={root}"])
    model = build_model(cfg)
    model.load_state_dict(b["model"])
    make_optimizer(model, cfg).load_state_dict(b["optimizer"])
    assert b["model"].keys() == a["model"].keys()
    assert max(float((a["model"][k] - b["model"][k]).abs().max()) for k in a["model"]) < 1e-5
    sa, sb = a["optimizer"]["state"], b["optimizer"]["state"]
    assert sa.keys() == sb.keys() and all(float((sa[i][k] - sb[i][k]).abs().max()) < 1e-6 for i in sa for k in sa[i])


def test_fsdp_resume_is_exact(fsdp_runs, tmp_path):
    data, root, _, two = fsdp_runs
    out = tmp_path / "resumed"
    _train(data, out, 2, 2, "distributed.strategy=fsdp")
    resumed = _train(data, out, 3, 2, "distributed.strategy=fsdp", "--extend")
    strip = lambda rows: [{k: v for k, v in r.items() if k != "seconds"} for r in rows]  # noqa: E731
    assert strip(resumed) == strip(two)  # bit for bit, step 3 after the sharded checkpoint was loaded back
    from safetensors.torch import load_file
    wa, wb = load_file(root / "two" / "model" / "model.safetensors"), load_file(out / "model" / "model.safetensors")
    assert all(torch.equal(wa[k], wb[k]) for k in wa)
