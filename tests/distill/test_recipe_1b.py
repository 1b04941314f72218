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
