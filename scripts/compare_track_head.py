"""Which correspondence head to learn: VGGT's track head against the per-pixel descriptor head, at equal steps.

Issue 24 asks to choose between training the tiny model's track head (model/track_head.py: VGGT's CoTracker-style
tracker over a correlation pyramid) and a per-pixel descriptor head trained with InfoNCE (model/match_head.py,
what ships) by measurement. This trains the track head on the frozen shipped model with the same data, the same
exact supervision, the same views / queries per step and the same learning-rate schedule as `distill train-match`
round 1, and scores it every --eval-every steps on the same held-out pairs and protocol as train-match's log
(`evaluate_matches`: the first 2 scenes of data/val_m30, 8 views, every ordered pair (i, j), grid queries every
4 px of view i with depth, scored where view j sees them; δ = share within 1 / 2 / 4 px; visibility accuracy over
every grid query). It prints the curve beside the descriptor head's round-1 curve
(runs/match/log.jsonl, when present) at the same steps, with the seconds a step took (one thread).

The track head tracks the queries of the first frame through all frames, so a pair (i, j) is scored by running
the 8 views with view i first. Its search starts at the query's own position and reaches as far as its
correlation pyramid: --corr-levels 5 --corr-radius 3 covers the whole image at 126² (the shipped tiny config's
3 levels of radius 2 reach 16 px, far short of these baselines; VGGT-1B uses 7 levels of radius 4).
Loss (VGGT's track loss, written here): per refinement iteration k of K, weight 0.8^(K-1-k), Huber (1 px) of
the track against the truth over the visible points of frames 1..S-1; plus binary cross-entropy of the visibility.

  python scripts/compare_track_head.py --steps 1000 --out ../track_cmp          # the run of the closing note
  python scripts/compare_track_head.py --steps 20 --eval-every 20 --eval-scenes 1 --out ../track_smoke   # a smoke run
"""
from __future__ import annotations

import argparse
import json
import random
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
import distill  # noqa: E402,F401 - before torch: sets the thread policy (renderers/threads.py)
import torch  # noqa: E402
import torch.nn.functional as F  # noqa: E402


def build_head(config, corr_levels: int, corr_radius: int):
    from model.track_head import TrackHead
    c = config
    return TrackHead(2 * c.embed_dim, patch_size=c.patch_size, features=c.track_features,
                     iterations=c.track_iterations, stride=c.track_stride, corr_levels=corr_levels,
                     corr_radius=corr_radius, hidden=c.track_hidden, depth=c.tracker_depth,
                     num_heads=c.tracker_num_heads, num_virtual_tracks=c.num_virtual_tracks,
                     out_channels=c.dpt_out_channels, layers=c.dpt_layers, chunk_frames=c.dpt_chunk_frames)


def truth(s: dict, xy0: torch.Tensor):
    """(xy [S, N, 2], visible [S, N]) of queries xy0 of view 0 in every view of sample s (view 0: itself)."""
    from distill.correspondence import exact_matches
    xs, vs = [xy0], [torch.ones(len(xy0), dtype=torch.bool)]
    for j in range(1, s["images"].shape[0]):
        xy, vis = exact_matches(s["depth"][0], s["depth"][j], s["K"][0], s["K"][j], s["cam_from_world"][0],
                                s["cam_from_world"][j], xy0)
        xs.append(xy)
        vs.append(vis)
    return torch.stack(xs), torch.stack(vs)


def track_loss(tracks: list, vis_pred: torch.Tensor, xy: torch.Tensor, vis: torch.Tensor):
    K = len(tracks)
    m = vis[1:].float()
    loss = 0.0
    for k, t in enumerate(tracks):
        err = F.huber_loss(t[0, 1:], xy[1:], reduction="none", delta=1.0).sum(-1)
        loss = loss + 0.8 ** (K - 1 - k) * (err * m).sum() / m.sum().clamp_min(1.0)
    bce = F.binary_cross_entropy(vis_pred[0, 1:].clamp(1e-6, 1 - 1e-6), m)
    return loss + bce, float((tracks[-1][0, 1:].detach() - xy[1:]).norm(dim=-1)[vis[1:]].mean())


@torch.no_grad()
def evaluate(model, head, data: str, scenes: int = 2, views: int = 8, step: int = 4) -> dict:
    from distill.correspondence import _nearest, exact_matches, pixel_grid
    from distill.data.sampling import load_scenes, make_sample
    errs, vp, vt = [], [], []
    for scene in load_scenes(Path(data), model.config.patch_size, scenes):
        S = min(views, scene.images.shape[0])
        for i in range(S):
            order = [i] + [j for j in range(S) if j != i]
            s = make_sample(scene, order, S)
            h, w = s["images"].shape[-2:]
            grid = pixel_grid(h, w, step)
            q = grid[_nearest(s["depth"][0], grid) > 0]
            x = s["images"][None]
            layers = model.aggregator(x, keep=set(model.config.dpt_layers))
            tracks, vis, _ = head(layers, x, model.aggregator.patch_start_idx, q[None])
            for j in range(1, S):
                xy, v = exact_matches(s["depth"][0], s["depth"][j], s["K"][0], s["K"][j], s["cam_from_world"][0],
                                      s["cam_from_world"][j], q)
                errs.append((tracks[-1][0, j] - xy).norm(dim=-1)[v])
                vp.append(vis[0, j] > 0.5)
                vt.append(v)
    e = torch.cat(errs)
    return {**{f"d{d}": 100 * float((e <= d).float().mean()) for d in (1, 2, 4, 8)},
            "vis_acc": 100 * float((torch.cat(vp) == torch.cat(vt)).float().mean()), "points": int(e.numel())}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", nargs="+", default=["data/train_m30", "data/train_m90", "data/train_mvar"])
    ap.add_argument("--eval-data", default="data/val_m30")
    ap.add_argument("--eval-scenes", type=int, default=2)
    ap.add_argument("--steps", type=int, default=1000, help="training steps")
    ap.add_argument("--schedule-steps", type=int, default=4000,
                    help="the cosine schedule's length (train-match round 1: 4000 steps)")
    ap.add_argument("--eval-every", type=int, default=250, help="steps between scores (train-match: 250)")
    ap.add_argument("--lr", type=float, default=1e-3)
    ap.add_argument("--views", type=int, default=4)
    ap.add_argument("--queries", type=int, default=256)
    ap.add_argument("--corr-levels", type=int, default=5)
    ap.add_argument("--corr-radius", type=int, default=3)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--out", type=Path, required=True, help="folder for log.jsonl and the head (outside the repo)")
    a = ap.parse_args(argv)
    torch.set_num_threads(a.threads)
    from distill.data.sampling import load_scenes, make_sample
    from distill.train import lr_factor
    from distill.weights import from_pretrained, shipped_weights
    from model.nvs import VGGTNVS

    model = from_pretrained(VGGTNVS, shipped_weights()[0]).eval()
    for p in model.parameters():
        p.requires_grad_(False)
    torch.manual_seed(a.seed)
    head = build_head(model.config, a.corr_levels, a.corr_radius)
    opt = torch.optim.AdamW(head.parameters(), lr=a.lr, weight_decay=1e-4)
    rng = random.Random(a.seed)
    scenes = [s for d in a.data for s in load_scenes(d, model.config.patch_size)
              if s.depth is not None and s.images.shape[0] >= a.views]
    a.out.mkdir(parents=True, exist_ok=True)
    log = (a.out / "log.jsonl").open("w")
    print(f"track head: {sum(p.numel() for p in head.parameters())} parameters, {len(scenes)} scenes, "
          f"corr levels {a.corr_levels} radius {a.corr_radius}, {a.steps} steps at {a.threads} thread(s)", flush=True)
    train_s, step, window = 0.0, 0, []
    while step < a.steps:
        t0 = time.perf_counter()
        scene = scenes[rng.randrange(len(scenes))]
        s = make_sample(scene, rng.sample(range(scene.images.shape[0]), a.views), a.views)
        valid = (s["depth"][0] > 0).nonzero().flip(-1).float()
        xy, vis = truth(s, valid)
        seen = vis[1:].any(0).nonzero()[:, 0]
        if seen.numel() < 8:
            continue
        g = torch.Generator().manual_seed(rng.randrange(1 << 30))
        pick = seen[torch.randperm(seen.numel(), generator=g)[:a.queries]]
        x = s["images"][None]
        with torch.no_grad():
            layers = model.aggregator(x, keep=set(model.config.dpt_layers))
        head.train()
        tracks, vp, _ = head(layers, x, model.aggregator.patch_start_idx, valid[pick][None])
        loss, px = track_loss(tracks, vp, xy[:, pick], vis[:, pick])
        for gr in opt.param_groups:  # train-match's schedule: warmup 100, cosine to 5 %
            gr["lr"] = a.lr * lr_factor(step, a.schedule_steps, 100, 0.05)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(head.parameters(), 1.0)
        opt.step()
        step += 1
        train_s += time.perf_counter() - t0
        window.append((float(loss.detach()), px))
        if step % a.eval_every == 0 or step == a.steps:
            head.eval()
            r = evaluate(model, head, a.eval_data, a.eval_scenes)
            rec = {"step": step, "minutes": train_s / 60, "s_per_step": train_s / step,
                   "loss": sum(w[0] for w in window) / len(window),
                   "train_px": sum(w[1] for w in window) / len(window), **r}
            window = []
            log.write(json.dumps(rec) + "\n")
            log.flush()
            print("track head: " + " ".join(f"{k} {v:.4g}" if isinstance(v, float) else f"{k} {v}"
                                            for k, v in rec.items()), flush=True)
    torch.save(head.state_dict(), a.out / "track_head.pt")
    ref = ROOT / "runs" / "match" / "log.jsonl"
    if ref.is_file():
        rows = [json.loads(l) for l in ref.open() if "eval_d2" in l]
        by_step = {q["step"]: q for q in rows}
        print("\n| steps | track head δ1 / δ2 / δ4, vis. acc. | descriptor head (round 1) δ1 / δ2 / δ4, "
              "vis. acc. |\n|---|---|---|")
        for l in (a.out / "log.jsonl").open():
            r = json.loads(l)
            q = by_step.get(r["step"])
            theirs = (f"{q['eval_d1']:.1f} / {q['eval_d2']:.1f} / {q['eval_d4']:.1f}, {q['eval_vis_acc']:.1f}"
                      if q else "-")
            print(f"| {r['step']} | {r['d1']:.1f} / {r['d2']:.1f} / {r['d4']:.1f}, {r['vis_acc']:.1f} | {theirs} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
