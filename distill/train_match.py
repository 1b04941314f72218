"""Training the match head (model.match_head) on exact correspondences of rendered scenes, the model frozen.

Each step draws a scene and `views` of its views (seeded), runs the frozen aggregator, computes the head's
descriptors and, for `pairs` ordered view pairs, the InfoNCE + sub-pixel loss (distill.correspondence.match_loss)
of `queries` pixels drawn among those of view i that view j sees (distill.correspondence.exact_matches). The run
folder holds checkpoint.pt (head, optimiser, step, random state: `resume` continues exactly), the head as it
ships (match_head.safetensors + .json, float16) and log.jsonl (one line per `log_every` steps, with the held-out
δ2 when `eval_data` is set).
"""
from __future__ import annotations

import json
import random
import sys
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import torch
from torch import Tensor

from .correspondence import evaluate_matches, exact_matches, match_loss, save_matcher
from .errors import DistillError
from .fsio import MARKER, atomic_text, atomic_write, check_output, is_ours, not_ours, output_lock
from .train import lr_factor


WARMUP_STEPS, MIN_LR_RATIO = 100, 0.05  # the learning rate: distill.train's warmup and cosine, to 5 % of lr


@dataclass
class MatchTrainSettings:
    data: list[str] = field(default_factory=list)   # dataset folders (render-dataset outputs)
    weights: str = ""                               # the frozen model ("" = the shipped one)
    out: str = "runs/match"
    steps: int = 4000
    lr: float = 1e-3
    views: int = 4
    pairs: int = 6
    queries: int = 256
    dim: int = 32
    local: int = 24
    seed: int = 0
    save_every: int = 250
    log_every: int = 50
    eval_data: str = ""                             # a held-out split scored every save (first eval_scenes)
    eval_scenes: int = 2
    max_scenes: int = 0                             # per data folder; 0 = all
    init: str = ""                                  # start from the match head in this folder ("" = random)
    stop_at: int = 0                                # end after this step, the schedule still over `steps` (how a
    #                                                 run stopped by hand and resumed with other steps is redone)
    augment: float = 0.0                            # photometric augmentation's strength (photometric_augment);
    #                                                 0 = none, as every shipped round was trained. Fine-tuned
    #                                                 from round 5 at 1 (2026-12-21), δ2 on data/val_var_mi fell
    #                                                 from 30.9 to 27.8 and on data/val_var from 28.6 to 24.0
    #                                                 by step 1,000 of 2,500; stopped there


def photometric_augment(images: Tensor, strength: float, generator: torch.Generator) -> Tensor:
    """The views of one sample, images [S, 3, H, W] in [0, 1], under one tone (exposure, contrast, gamma, colour
    balance) shared by all of them and a blur and pixel noise of each view's own, drawn from `generator`.
    strength 1: gain exp(±0.35), contrast exp(±0.25), gamma exp(±0.3), channel gains exp(±0.06), a Gaussian blur
    of up to 1 px, noise of standard deviation up to 0.05.

    What it stands for: a path tracer's tone, filtered textures and sampling noise (data/eval_varied and the ring
    splits are Mitsuba's, the match head's first training sets GL's). Measured on data/eval_varied against the same
    scenes rendered by GL (δ2 of the round-5 head, 34.8 on GL's): Mitsuba's 21.1; GL's under one darker tone for
    all views (gamma 1.2, gain 0.9) 21.4; under a 0.7 px blur and noise of 0.02, 29.1. The tone is shared: drawn
    for each view apart (at strength 0.3 it took the round-5 head from 32.9 to 10.3 on data/val_var_mi, at 1 to
    2.8), a run fine-tuned with it fell from 32.9 to 15.9 in 500 steps. The correspondences do not change:
    geometry moves pixels, this never does. strength 0 returns `images` itself."""
    if strength <= 0:
        return images
    S = images.shape[0]

    def u(*shape):  # uniform in [-strength, strength]
        return (torch.rand(*shape, generator=generator) * 2 - 1) * strength

    sigma_blur = strength * torch.rand(S, generator=generator)                   # px
    t = torch.arange(-2, 3, dtype=images.dtype)
    kern = torch.exp(-0.5 * (t[None] / sigma_blur.clamp_min(1e-3)[:, None]) ** 2)
    kern = kern / kern.sum(-1, keepdim=True)                                      # [S, 5]
    x = torch.nn.functional.pad(images.clamp(0, 1), (2, 2, 2, 2), mode="replicate")
    x = sum(kern[:, k, None, None, None] * x[..., k:k + x.shape[-1] - 4] for k in range(5))
    x = sum(kern[:, k, None, None, None] * x[..., k:k + x.shape[-2] - 4, :] for k in range(5))
    x = x ** torch.exp(0.3 * u(1, 1, 1, 1))
    mean = x.mean()
    x = (x - mean) * torch.exp(0.25 * u(1, 1, 1, 1)) + mean
    x = x * torch.exp(0.35 * u(1, 1, 1, 1)) * torch.exp(0.06 * u(1, 3, 1, 1))
    sigma = 0.05 * strength * torch.rand(S, 1, 1, 1, generator=generator)
    x = x + sigma * torch.randn(x.shape, generator=generator)
    return x.clamp(0, 1)


def train_matcher(st: MatchTrainSettings, resume: bool = False, progress: bool = True) -> Path:
    """Train (or with `resume` continue) a match head into st.out; returns the run folder."""
    from model.match_head import MatchHead
    from model.nvs import VGGTNVS

    from .data.sampling import load_scenes, make_sample
    from .weights import from_pretrained, shipped_weights

    if not st.data:
        raise DistillError("--data: pass at least one dataset folder (distill render-dataset output)")
    if st.views < 2 or st.pairs < 1 or st.queries < 1:
        raise DistillError("--views must be >= 2, --pairs and --queries >= 1")
    if not 0 <= st.augment <= 2:
        raise DistillError(f"--augment: expected a strength from 0 (none) to 2, got {st.augment}")
    out = Path(st.out)
    ck = out / "checkpoint.pt"
    if resume and not ck.is_file():
        raise DistillError(f"--out {out}: no checkpoint.pt to resume; start without --resume")
    if resume and not is_ours(out):
        raise not_ours(out, "--out")
    if not resume:  # a new run goes into a new folder: nothing of the user's is ever overwritten
        check_output(out, st.data, overwrite=False, folder=True)
    weights = Path(st.weights) if st.weights else shipped_weights()[0]
    model = from_pretrained(VGGTNVS, weights).eval()
    for p in model.parameters():
        p.requires_grad_(False)
    torch.manual_seed(st.seed)
    head = MatchHead(model.config, dim=st.dim, local=st.local)
    if st.init and not resume:  # fine-tune: the saved head's weights (its dim and local width must be these)
        from .correspondence import load_matcher

        start = load_matcher(st.init, model.config)
        if (start.dim, start.local_channels) != (head.dim, head.local_channels):
            raise DistillError(f"--init {st.init}: its head has dim {start.dim} and local {start.local_channels}; "
                               f"pass --dim {start.dim} --local {start.local_channels}")
        head.load_state_dict(start.state_dict())
    opt = torch.optim.AdamW(head.parameters(), lr=st.lr, weight_decay=1e-4)
    rng = random.Random(st.seed)
    step = 0
    if resume:
        state = torch.load(ck, map_location="cpu", weights_only=False)
        head.load_state_dict(state["head"])
        opt.load_state_dict(state["opt"])
        step = state["step"]
        rng.setstate(state["rng"])
        torch.set_rng_state(state["torch_rng"])
    scenes = [s for d in st.data for s in load_scenes(d, model.config.patch_size, st.max_scenes)
              if s.depth is not None and s.images.shape[0] >= st.views]
    if not scenes:
        raise DistillError(f"--data {st.data}: no scene with depth and at least {st.views} views")
    with output_lock(out):
        if not resume:
            out.mkdir(parents=True)
            (out / MARKER).write_text("written by distill train-match\n")
        atomic_text(out / "settings.json", json.dumps(asdict(st), indent=2) + "\n")
        return _loop(st, model, head, opt, rng, step, scenes, out, ck, progress)


def _loop(st, model, head, opt, rng, step, scenes, out: Path, ck: Path, progress: bool) -> Path:
    from .data.sampling import make_sample

    log = (out / "log.jsonl").open("a")
    t0 = time.perf_counter()
    window: list[dict] = []
    while step < st.steps and not (st.stop_at and step >= st.stop_at):
        scene = scenes[rng.randrange(len(scenes))]
        views = rng.sample(range(scene.images.shape[0]), st.views)
        s = make_sample(scene, views, st.views)
        x = s["images"]
        if st.augment > 0:  # its own stream, so that augment 0 replays rounds 1-5 exactly
            x = photometric_augment(x, st.augment, torch.Generator().manual_seed(rng.randrange(1 << 30)))
        x = x[None]
        with torch.no_grad():
            layers = model.aggregator(x, keep=set(model.config.dpt_layers))
        desc = head(layers, x, model.aggregator.patch_start_idx)[0]                  # [S, D, H, W]
        h, w = desc.shape[-2:]
        losses, stats = [], []
        pair_list = [(i, j) for i in range(st.views) for j in range(st.views) if i != j]
        for i, j in rng.sample(pair_list, min(st.pairs, len(pair_list))):
            valid = s["depth"][i] > 0
            yx = valid.nonzero()
            if yx.shape[0] == 0:
                continue
            xy_i = yx.flip(-1).float()
            xy_j, vis = exact_matches(s["depth"][i], s["depth"][j], s["K"][i], s["K"][j], s["cam_from_world"][i],
                                      s["cam_from_world"][j], xy_i)
            idx = vis.nonzero()[:, 0]
            if idx.numel() < 8:
                continue
            g = torch.Generator().manual_seed(rng.randrange(1 << 30))
            pick = idx[torch.randperm(idx.numel(), generator=g)[:st.queries]]
            loss, stat = match_loss(desc[i], desc[j], xy_i[pick], xy_j[pick], head.temperature)
            losses.append(loss)
            stats.append(stat)
        if not losses:
            continue
        for gr in opt.param_groups:
            gr["lr"] = st.lr * lr_factor(step, st.steps, WARMUP_STEPS, MIN_LR_RATIO)
        loss = torch.stack(losses).mean()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(head.parameters(), 1.0)
        opt.step()
        step += 1
        window.append({"loss": float(loss.detach()), **{k: sum(d[k] for d in stats) / len(stats) for k in stats[0]}})
        if step % st.log_every == 0 or step == st.steps:
            rec = {"step": step, "minutes": (time.perf_counter() - t0) / 60,
                   **{k: sum(d[k] for d in window) / len(window) for k in window[0]},
                   "temperature": float(head.temperature.detach())}
            window = []
            if st.eval_data and (step % st.save_every == 0 or step == st.steps):
                head.eval()
                tab = evaluate_matches(model, head, st.eval_data, max_scenes=st.eval_scenes, sift=False,
                                       progress=False)
                head.train()
                r = next(iter(tab.rows.values()))
                rec |= {"eval_d1": r["d1"], "eval_d2": r["d2"], "eval_d4": r["d4"], "eval_vis_acc": r["vis_acc"]}
            log.write(json.dumps(rec) + "\n")
            log.flush()
            if progress:
                print("train-match: " + " ".join(f"{k} {v:.4g}" if isinstance(v, float) else f"{k} {v}"
                                                 for k, v in rec.items()), file=sys.stderr, flush=True)
        if step % st.save_every == 0 or step == st.steps or step == st.stop_at:
            state = {"head": head.state_dict(), "opt": opt.state_dict(), "step": step, "rng": rng.getstate(),
                     "torch_rng": torch.get_rng_state()}
            atomic_write(ck, lambda p: torch.save(state, p))
            save_matcher(head, out)
    log.close()
    return out
