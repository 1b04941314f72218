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

# the unfrozen recipe at the `tiny` size on a streamed set, 3 steps at a constant rate after warmup (so --extend is
# a plain resume)
FSDP_OVERRIDES = [o for o in recipe.OVERRIDES if not o.startswith(("steps=", "checkpoint_every="))] + [
    "model.config=tiny", "model.freeze_aggregator=false", "checkpoint_every=2", "optim.min_lr_ratio=1",
    "data.loader=stream"]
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
    """One process unsharded reading the set itself, and 2 processes under torchrun (gloo) with the model sharded
    by FSDP2, each reading its share of every global batch with 2 DataLoader workers: 3 steps each."""
    root = tmp_path_factory.mktemp("fsdp")
    data = recipe.write_data(root / "data")
    one = _train(data, root / "one", 3)
    two = _train(data, root / "two", 3, 2, "distributed.strategy=fsdp", "data.workers=2")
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


def _objective_under_cpu_autocast(data, rank=None):
    """The unfrozen tiny recipe's loss and gradient norm under CPU bf16 autocast: both scenes' samples in one batch,
    or (under torchrun) scene `rank`'s alone with the model sharded, its parameters gathered in bf16."""
    import torch.distributed as dist

    from distill import parallel

    cfg = load_config(recipe.CONFIG, recipe.OVERRIDES + [f"data.path={data}", "out=/tmp/unused", "model.config=tiny",
                                                          "model.freeze_aggregator=false"])
    torch.manual_seed(0)
    model = build_model(cfg).train()
    gathered = {}  # the dtypes parameters have while their module runs
    if rank is not None:
        parallel.shard(model, torch.device("cpu"), bf16=True)
        for name, module in (("aggregator", model.aggregator.frame_blocks[0].mlp), ("depth_head", model.depth_head)):
            module.register_forward_pre_hook(  # `and None`: a pre-hook returning a value replaces the input
                lambda m, _, name=name: gathered.setdefault(name, str(next(m.parameters()).dtype)) and None)
    scenes = load_scenes(data, 14)
    batch = collate([make_sample(scenes[i], [0, 1, 2], 2) for i in ([rank] if rank is not None else [0, 1])],
                    torch.device("cpu"))
    torch.manual_seed(1)
    loss, _ = make_objective(cfg)(model, batch, lambda: torch.autocast("cpu", dtype=torch.bfloat16))
    loss.backward()
    norm = parallel.full_norm(torch.nn.utils.clip_grad_norm_([p for p in model.parameters() if p.requires_grad],
                                                              float("inf")))
    if rank is not None:
        loss = loss.detach().clone()
        dist.all_reduce(loss)
        loss /= dist.get_world_size()
    return float(loss.detach()), float(norm), gathered


def test_fsdp_bf16_gathers_give_the_unsharded_autocast_loss(tmp_path):
    """distill.parallel.shard(bf16=True), the policy amp selects on CUDA, run on the CPU under bf16 autocast with
    2 processes (this file as the worker): against the unsharded model under the same autocast."""
    data = recipe.write_data(tmp_path / "data")
    env = dict(os.environ, OMP_NUM_THREADS="1", PYTHONPATH=str(ROOT))
    env.pop("WORLD_SIZE", None)
    proc = subprocess.run([sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node=2",
                           __file__, str(data)], env=env, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    sharded = json.loads(proc.stdout.strip().splitlines()[-1])
    loss, norm, _ = _objective_under_cpu_autocast(data)
    assert sharded["gathered"] == {"aggregator": "torch.bfloat16", "depth_head": "torch.float32"}
    assert abs(sharded["loss"] - loss) <= 1e-3 * loss  # bf16 products (LayerScale) where autocast keeps fp32
    assert abs(sharded["grad_norm"] - norm) <= recipe.BF16_TOLERANCE * norm
    print(f"bf16-gathered FSDP against unsharded, both under CPU bf16 autocast: loss {sharded['loss']:.6f} / "
          f"{loss:.6f}, grad norm {sharded['grad_norm']:.5f} / {norm:.5f}")


if __name__ == "__main__":  # the worker of the test above, under torchrun
    import torch.distributed as dist

    dist.init_process_group("gloo")
    loss, norm, gathered = _objective_under_cpu_autocast(Path(sys.argv[1]), dist.get_rank())
    if dist.get_rank() == 0:
        print(json.dumps({"loss": loss, "grad_norm": norm, "gathered": gathered}), flush=True)
    # every rank past its last collective before either tears gloo down, then leave without interpreter
    # finalisation: a gloo worker thread still holding a tensor when Python's objects are torn down aborts the
    # process ("terminate called without an active exception"), seen once in ~100 CI runs on a loaded machine
    dist.barrier()
    dist.destroy_process_group()
    sys.stderr.flush()
    os._exit(0)
