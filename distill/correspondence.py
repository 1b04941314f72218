"""Dense correspondences the model learns, from the exact ones rendered depth and cameras give for free.

- `exact_matches`: where view j sees the surface point under a pixel of view i (its depth lifted, projected into
  j, kept where j's own depth agrees): the supervision and the truth of the evaluation.
- `match_loss`: InfoNCE of a query pixel's descriptor against every pixel of the other view (the true pixel, or
  its bilinear neighbours, is the positive), plus a sub-pixel term on the soft-argmax in a small window.
- `match_pair`: a query's best pixel in the other view, refined to sub-pixel by the soft-argmax around it, with
  a cycle check (matching back lands within `cycle_px` of the query) as the visibility decision.
- `load_matcher` / `describe`: the shipped match head and the descriptors of a batch of views.
- `evaluate_matches`: TAP-Vid's δ (the share of tracks within 1, 2, 4, 8 px) and visibility accuracy on held-out
  pairs, beside SIFT (pycolmap) on the same pairs.

Pixels are OpenCV's: (x, y) with the first pixel's centre at (0, 0). Descriptors are [S, D, H, W], unit length.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import torch
import torch.nn.functional as F
from torch import Tensor

from .errors import DistillError

F64 = torch.float64
MATCH_WEIGHTS = "match_head.safetensors"
MATCH_CONFIG = "match_head.json"
# the sub-pixel step of matching (match_pair, match_views_batched, match_near): the soft-argmax over a
# (2 REFINE_RADIUS + 1)^2 window of similarity / temperature x REFINE_SHARPEN around the best pixel. Training's
# sub-pixel term (match_loss) keeps radius 2 at the head's temperature. Chosen on validation scenes
# (data/val_m30, 4 scenes, 120,922 queries; share within 2 px): radius 2 at the temperature 70.51, radius 2 at
# half of it 70.61, radius 3 at half 70.87, radius 1 at half 69.93.
REFINE_RADIUS = 3
REFINE_SHARPEN = 2.0


class MatchError(DistillError):
    """Bad input to the correspondence functions (shapes, sizes, missing weights)."""


# ----------------------------------------------------------------------------- exact correspondences

def _nearest(depth: Tensor, xy: Tensor) -> Tensor:
    """depth [H, W] at the pixels nearest xy [N, 2] (clamped to the image)."""
    h, w = depth.shape
    u = xy[:, 0].round().long().clamp(0, w - 1)
    v = xy[:, 1].round().long().clamp(0, h - 1)
    return depth[v, u]


def exact_matches(depth_i: Tensor, depth_j: Tensor, K_i: Tensor, K_j: Tensor, E_i: Tensor, E_j: Tensor,
                  xy_i: Tensor, tolerance: float = 0.03) -> tuple[Tensor, Tensor]:
    """Where view j sees what pixels `xy_i` [N, 2] of view i see: (xy_j [N, 2], visible [N] bool).

    depth_* [H, W] z-depth (0 = none), K_* [3, 3], E_* cam_from_world [3, 4] in one world. A pixel is visible in j
    when it has depth in i, lands in front of camera j and inside its image, and j's depth at the nearest pixel
    agrees with the projected z within `tolerance` (relative): occluded and off-image points are not visible.
    Not differentiable (supervision and evaluation)."""
    xy = xy_i.to(F64)
    z = _nearest(depth_i.to(F64), xy)
    Ki, Kj, Ei, Ej = (t.to(F64) for t in (K_i, K_j, E_i, E_j))
    cam_i = torch.stack([(xy[:, 0] - Ki[0, 2]) / Ki[0, 0] * z, (xy[:, 1] - Ki[1, 2]) / Ki[1, 1] * z, z], -1)
    world = (cam_i - Ei[:, 3]) @ Ei[:, :3]
    cam_j = world @ Ej[:, :3].T + Ej[:, 3]
    zj = cam_j[:, 2]
    safe = torch.where(zj > 1e-9, zj, torch.ones_like(zj))
    xy_j = torch.stack([Kj[0, 0] * cam_j[:, 0] / safe + Kj[0, 2], Kj[1, 1] * cam_j[:, 1] / safe + Kj[1, 2]], -1)
    h, w = depth_j.shape
    inside = (xy_j[:, 0] > -0.5) & (xy_j[:, 0] < w - 0.5) & (xy_j[:, 1] > -0.5) & (xy_j[:, 1] < h - 0.5)
    dj = _nearest(depth_j.to(F64), xy_j.nan_to_num(0.0))
    visible = (z > 0) & (zj > 1e-9) & inside & (dj > 0) & ((dj - zj).abs() < tolerance * zj)
    return xy_j.to(torch.float32), visible


def pixel_grid(h: int, w: int, step: int, device=None) -> Tensor:
    """Pixel centres on a regular grid every `step` px, offset by step // 2: [N, 2] (x, y), float32."""
    ys = torch.arange(step // 2, h, step, device=device)
    xs = torch.arange(step // 2, w, step, device=device)
    gy, gx = torch.meshgrid(ys, xs, indexing="ij")
    return torch.stack([gx, gy], -1).reshape(-1, 2).float()


# ----------------------------------------------------------------------------- the loss

def _window_offsets(radius: int, device) -> Tensor:
    r = torch.arange(-radius, radius + 1, device=device)
    oy, ox = torch.meshgrid(r, r, indexing="ij")
    return torch.stack([ox, oy], -1).reshape(-1, 2)  # [(2r+1)^2, 2]


def _dots(rows: Tensor, idx: Tensor, q: Tensor) -> Tensor:
    """rows[idx] . q for each of the K indices of each query: rows [HW, D], idx [N, K], q [N, D] -> [N, K]. The
    gather is index_select on the flattened indices, which on the CPU runs about 4x faster than rows[idx] for the
    same numbers."""
    return (rows.index_select(0, idx.reshape(-1)).view(*idx.shape, rows.shape[1]) * q[:, None, :]).sum(-1)


def _soft_refine(logits_fn, centre: Tensor, h: int, w: int, radius: int) -> Tensor:
    """Soft-argmax of logits over a (2r+1)^2 window around integer `centre` [N, 2]: xy [N, 2] float.
    `logits_fn(idx [N, K]) -> [N, K]` gives the logits at flat pixel indices (windows clamped to the image)."""
    off = _window_offsets(radius, centre.device)
    pos = centre[:, None, :] + off[None]                                  # [N, K, 2]
    pos = torch.stack([pos[..., 0].clamp(0, w - 1), pos[..., 1].clamp(0, h - 1)], -1)
    idx = pos[..., 1] * w + pos[..., 0]
    p = torch.softmax(logits_fn(idx), dim=-1)
    return (p[..., None] * pos.float()).sum(1)


def match_loss(desc_i: Tensor, desc_j: Tensor, xy_i: Tensor, xy_j: Tensor, temperature: Tensor,
               radius: int = 2) -> tuple[Tensor, dict]:
    """InfoNCE + sub-pixel loss of queries at integer pixels `xy_i` [N, 2] of view i whose true positions in view j
    are `xy_j` [N, 2] (all visible). desc_* [D, H, W] unit descriptors; temperature a scalar tensor.

    The positive of the InfoNCE is the true position spread over its four nearest pixels by bilinear weights
    (a soft label: the true point is rarely a pixel centre); the sub-pixel term is the mean L1 distance in pixels
    between the soft-argmax in a (2 radius + 1)^2 window around the true position's nearest pixel and the true
    position, which teaches the descriptors the sharpness the refinement needs. Returns (loss, stats) with
    stats the two terms (detached floats)."""
    d, h, w = desc_j.shape
    q = desc_i[:, xy_i[:, 1].long(), xy_i[:, 0].long()].T / temperature    # [N, D], scaled once
    flat_t = desc_j.reshape(d, h * w).T                                   # [HW, D]
    # only the normaliser needs every pixel; the positives' and the window's logits are computed at their pixels
    # (a gather from the [N, HW] logits would cost a dense [N, HW] scatter in backward)
    log_norm = torch.logsumexp(q @ flat_t.T, dim=-1)                       # [N]

    def logits_at(idx: Tensor) -> Tensor:                                  # idx [N, K] flat -> [N, K]
        return (flat_t[idx] * q[:, None, :]).sum(-1)

    x0 = xy_j[:, 0].floor().clamp(0, w - 1)
    y0 = xy_j[:, 1].floor().clamp(0, h - 1)
    fx, fy = (xy_j[:, 0] - x0).clamp(0, 1), (xy_j[:, 1] - y0).clamp(0, 1)
    x1, y1 = (x0 + 1).clamp(max=w - 1), (y0 + 1).clamp(max=h - 1)
    corners = torch.stack([y0 * w + x0, y0 * w + x1, y1 * w + x0, y1 * w + x1], -1).long()   # [N, 4]
    weights = torch.stack([(1 - fx) * (1 - fy), fx * (1 - fy), (1 - fx) * fy, fx * fy], -1)
    nce = (log_norm - (weights * logits_at(corners)).sum(-1)).mean()
    centre = xy_j.round().long()
    centre = torch.stack([centre[:, 0].clamp(0, w - 1), centre[:, 1].clamp(0, h - 1)], -1)
    refined = _soft_refine(logits_at, centre, h, w, radius)
    sub = (refined - xy_j).abs().sum(-1).mean()
    return nce + 0.1 * sub, {"nce": float(nce.detach()), "subpixel_px": float(sub.detach())}


# ----------------------------------------------------------------------------- matching

@dataclass
class PairMatches:
    """Matches of queries xy_i [N, 2] of view i: xy_j [N, 2] (sub-pixel), score [N] (cosine similarity of the
    best pixel), cycle [N] (distance in px from the query to where matching back from xy_j lands), and
    `visible` [N] bool: cycle <= cycle_px and score >= min_score (the matcher's visibility decision); `ratio` [N]
    (set by `second_best_ratio`, NaN until then): how close the best similarity elsewhere in view j comes to the
    match's."""
    xy_i: Tensor
    xy_j: Tensor
    score: Tensor
    cycle: Tensor
    visible: Tensor
    ratio: Tensor | None = None


def _best(q: Tensor, flat: Tensor, chunk: int = 512) -> tuple[Tensor, Tensor]:
    """Best flat index and its similarity for each row of q [N, D] against flat [D, HW], in chunks of queries."""
    idx, score = [], []
    for s in range(0, q.shape[0], chunk):
        sim = q[s:s + chunk] @ flat
        v, i = sim.max(-1)
        idx.append(i)
        score.append(v)
    if not idx:
        return torch.zeros(0, dtype=torch.long, device=q.device), torch.zeros(0, device=q.device)
    return torch.cat(idx), torch.cat(score)


def _pooled(desc: Tensor, factor: int) -> Tensor:
    """Descriptors [D, H, W] averaged over factor x factor cells and renormalised: [D, H', W'] (ceil)."""
    if factor == 1:
        return desc
    return F.normalize(F.avg_pool2d(desc[None], factor, factor, ceil_mode=True)[0], dim=0, eps=1e-6)


def _search(q: Tensor, desc: Tensor, coarse: int, radius: int, pooled: Tensor | None = None) -> tuple[Tensor, Tensor]:
    """Best pixel of desc [D, H, W] for each query descriptor q [N, D]: exhaustive over the map pooled by `coarse`
    (`pooled`, when the caller has it), then over the full-resolution pixels of a (2 radius + 1)^2 window around
    the winning cell's centre (radius >= coarse // 2 covers the cell). Returns (xy [N, 2] long, similarity [N])."""
    d, h, w = desc.shape
    pooled = _pooled(desc, coarse) if pooled is None else pooled
    pw = pooled.shape[-1]
    cell, _ = _best(q, pooled.reshape(d, -1))
    if coarse == 1:
        xy = torch.stack([cell % w, cell // w], -1)
        return xy, (q * desc[:, xy[:, 1], xy[:, 0]].T).sum(-1)
    centre = torch.stack([(cell % pw) * coarse + coarse // 2, (cell // pw) * coarse + coarse // 2], -1)
    off = _window_offsets(radius, q.device)
    pos = centre[:, None, :] + off[None]
    pos = torch.stack([pos[..., 0].clamp(0, w - 1), pos[..., 1].clamp(0, h - 1)], -1)   # [N, K, 2]
    flat_t = desc.reshape(d, -1).T.contiguous()
    sim = _dots(flat_t, pos[..., 1] * w + pos[..., 0], q)                                # [N, K]
    v, k = sim.max(-1)
    return pos[torch.arange(len(q)), k], v


@torch.no_grad()
def match_pair(desc_i: Tensor, desc_j: Tensor, xy_i: Tensor, temperature: float, *, radius: int = 2,
               cycle_px: float = 2.0, min_score: float = 0.5, coarse: int = 1,
               pooled: tuple[Tensor, Tensor] | None = None, refine_radius: int = REFINE_RADIUS,
               sharpen: float = REFINE_SHARPEN) -> PairMatches:
    """Match integer query pixels xy_i [N, 2] of view i into view j (descriptors [D, H, W] each, unit length): the
    most similar pixel of j, refined by the soft-argmax of similarity / temperature x sharpen in a
    (2 refine_radius + 1)^2 window, then matched back to i for the cycle check. `coarse` > 1 searches the map
    averaged over coarse x coarse cells first, then the full-resolution pixels within `radius` (at least coarse) of
    the best cell (coarse^2 times less work for the exhaustive part; `pooled`: the two maps already pooled, (i's,
    j's)). float32."""
    d, h, w = desc_j.shape
    if desc_i.shape[0] != d:
        raise MatchError(f"descriptors: {desc_i.shape[0]} and {d} channels; pass descriptors of one head")
    xy_i = xy_i.long()
    q = desc_i[:, xy_i[:, 1], xy_i[:, 0]].T.contiguous()
    flat_j = desc_j.reshape(d, -1).T.contiguous()                          # [HW, D]
    pi, pj = pooled if pooled is not None else (None, None)
    centre, score = _search(q, desc_j, coarse, max(radius, coarse), pj)
    xy_j = _soft_refine(lambda idx: _dots(flat_j, idx, q) * (sharpen / temperature), centre, h, w, refine_radius)
    back_q = desc_j[:, centre[:, 1], centre[:, 0]].T.contiguous()
    back_xy, _ = _search(back_q, desc_i, coarse, max(radius, coarse), pi)
    cycle = (back_xy.float() - xy_i.float()).norm(dim=-1)
    visible = (cycle <= cycle_px) & (score >= min_score)
    return PairMatches(xy_i.float(), xy_j, score, cycle, visible)


def _cell_offsets(coarse: int, margin: int, device) -> Tensor:
    """Full-resolution offsets from a pooled cell's first pixel that cover the cell and `margin` pixels around it:
    [(coarse + 2 margin)^2, 2] (x, y). The margin catches a best pixel near the cell's border whose neighbour across
    it scores higher."""
    r = torch.arange(-margin, coarse + margin, device=device)
    oy, ox = torch.meshgrid(r, r, indexing="ij")
    return torch.stack([ox, oy], -1).reshape(-1, 2)


def _argmax_last(x: Tensor, block: int = 32) -> Tensor:
    """x.argmax(-1) in two levels: the best block of `block` entries by their maxima, then the best entry inside it
    (the first maximum, as argmax gives). On the CPU torch's amax is vectorised and argmax is not: 2-3x faster
    over a thousand entries."""
    *lead, n = x.shape
    if n <= 2 * block:
        return x.argmax(-1)
    pad = (-n) % block
    if pad:
        x = F.pad(x, (0, pad), value=float("-inf"))
    blocks = x.reshape(-1, (n + pad) // block, block)
    top = blocks.amax(-1).argmax(-1)
    inner = blocks[torch.arange(blocks.shape[0], device=x.device), top].argmax(-1)
    return (top * block + inner).view(*lead)


def _cell_blocks(desc: Tensor, coarse: int, margin: int) -> Tensor:
    """Every pooled cell's full-resolution pixels with `margin` pixels around, as one contiguous block a cell:
    desc [S, D, H, W] -> [S * P, D, K] with P = ceil(H / coarse) * ceil(W / coarse) cells, K = (coarse + 2 margin)^2
    in _cell_offsets' order (D before K: a query's product with a block is then one row times a matrix, which
    torch.bmm runs 3x faster than a matrix times a column); pixels outside the image repeat the nearest edge
    pixel (as clamping does)."""
    S, d, h, w = desc.shape
    ph, pw = -(-h // coarse), -(-w // coarse)
    padded = F.pad(desc, (margin, pw * coarse + margin - w, margin, ph * coarse + margin - h), mode="replicate")
    k = coarse + 2 * margin
    cols = F.unfold(padded, k, stride=coarse)                                 # [S, D * K, P]
    return cols.view(S, d, k * k, ph * pw).permute(0, 3, 1, 2).reshape(S * ph * pw, d, k * k).contiguous()


def _search_maps(q: Tensor, pooled: Tensor, blocks: Tensor, maps: Tensor, h: int, w: int, coarse: int,
                 margin: int, budget: int = 1 << 18) -> tuple[Tensor, Tensor]:
    """Best pixel of each map in `maps` [M] for every query q [N, D]: exhaustive over the maps pooled by `coarse`
    (pooled [S, D, P]), then over the full-resolution pixels of the winning cell and `margin` pixels around it
    (blocks [S * P, D, K] from _cell_blocks). Work goes in chunks of about `budget` similarities, which stay in
    the cache. Returns (xy [N, M, 2] long, similarity [N, M])."""
    n, m, d = q.shape[0], len(maps), q.shape[1]
    p, k = pooled.shape[-1], blocks.shape[2]
    pw = -(-w // coarse)
    target = pooled[maps].permute(1, 0, 2).reshape(d, m * p)
    step = max(1, budget // (m * p))
    cell = torch.cat([_argmax_last((q[s:s + step] @ target).view(-1, m, p)) for s in range(0, n, step)]
                     ) if n else torch.zeros(0, m, dtype=torch.long)     # [N, M]
    rows = ((maps * p)[None, :] + cell).reshape(-1)                       # block index of each (query, map)
    qm = q.repeat_interleave(m, dim=0)[:, None, :]                        # [N * M, 1, D]
    step = max(1, budget // k)
    sims = [torch.bmm(qm[s:s + step], blocks.index_select(0, rows[s:s + step]))[:, 0]
            for s in range(0, n * m, step)]
    v, best = (torch.cat(sims) if sims else torch.zeros(0, k)).max(-1)
    off = _cell_offsets(coarse, margin, q.device)[best]                   # [N * M, 2]
    cell = cell.reshape(-1)
    xy = torch.stack([((cell % pw) * coarse + off[:, 0]).clamp(0, w - 1),
                      ((cell // pw) * coarse + off[:, 1]).clamp(0, h - 1)], -1)
    return xy.view(n, m, 2), v.view(n, m)


@torch.no_grad()
def match_views_batched(descriptors: Tensor, queries: list[Tensor], pairs: list[tuple[int, int]],
                        temperature: float, *, refine_radius: int = REFINE_RADIUS, sharpen: float = REFINE_SHARPEN,
                        cycle_px: float = 2.0, min_score: float = 0.5, coarse: int = 4,
                        margin: int = 1) -> dict[tuple[int, int], PairMatches]:
    """match_pair's matching for many pairs of S views at once: descriptors [S, D, H, W] (unit length), `queries`
    [N_i, 2] integer pixels of each view, `pairs` the ordered pairs (i, j) to match i's queries into. The search is
    coarse to fine: every query against the `coarse`-pooled maps of all its target views in one product, then the
    full-resolution pixels of the winning cell and a one-pixel margin, the soft-argmax, and the cycle check (every
    match's pixel searched back in i, batched over the views that match into i). `coarse` >= 2."""
    if coarse < 2:
        raise MatchError(f"match_views_batched: coarse must be >= 2 (got {coarse}); match_pair searches exhaustively")
    S, d, h, w = descriptors.shape
    desc = descriptors.float()
    pooled = F.normalize(F.avg_pool2d(desc, coarse, coarse, ceil_mode=True), dim=1, eps=1e-6).flatten(2)  # [S, D, P]
    flat = desc.permute(0, 2, 3, 1).reshape(S * h * w, d).contiguous()                                 # [S*HW, D]
    blocks = _cell_blocks(desc, coarse, margin)                                                                # [S*P, D, K]
    targets: dict[int, list[int]] = {}
    for i, j in pairs:
        targets.setdefault(i, []).append(j)
    fwd = {}
    for i, js in targets.items():
        xy_i = queries[i].long()
        q = desc[i][:, xy_i[:, 1], xy_i[:, 0]].T.contiguous()
        maps = torch.tensor(js)
        centre, score = _search_maps(q, pooled, blocks, maps, h, w, coarse, margin)    # [N, M, 2], [N, M]
        for k, j in enumerate(js):
            c = centre[:, k]
            fl = flat[j * h * w:(j + 1) * h * w]
            xy_j = _soft_refine(lambda idx: _dots(fl, idx, q) * (sharpen / temperature), c, h, w, refine_radius)
            fwd[(i, j)] = (xy_i, c, score[:, k], xy_j)
    # the cycle check: every match's pixel in j searched back in i, one product per view i
    out = {}
    for i in {p[0] for p in pairs}:
        keys = [p for p in pairs if p[0] == i]
        back_q = torch.cat([flat[j * h * w + fwd[(i, j)][1][:, 1] * w + fwd[(i, j)][1][:, 0]] for _, j in keys])
        back, _ = _search_maps(back_q, pooled, blocks, torch.tensor([i]), h, w, coarse, margin)
        start = 0
        for key in keys:
            xy_i, c, score, xy_j = fwd[key]
            n = len(xy_i)
            cycle = (back[start:start + n, 0].float() - xy_i.float()).norm(dim=-1)
            start += n
            out[key] = PairMatches(xy_i.float(), xy_j, score, cycle, (cycle <= cycle_px) & (score >= min_score))
    return out


@torch.no_grad()
def second_best_ratio(descriptors: Tensor, matches: dict[tuple[int, int], PairMatches], *, coarse: int = 4,
                      cells: int = 2) -> None:
    """Lowe's ratio test on the descriptors, for every visible match of `matches` ({(i, j): PairMatches}, as
    match_views_batched returns; set in place as PairMatches.ratio, NaN where not visible): the best cosine
    similarity of the query's descriptor to view j's descriptors pooled by `coarse`, over the cells more than
    `cells` cells (in x or y) from the match's own cell, divided by the best over every cell. Near 1 the match has
    a rival elsewhere, as on a repeated texture (a checkerboard's squares): the cycle check cannot see that, as the
    rival matches back as well."""
    S, d, h, w = descriptors.shape
    pooled = F.normalize(F.avg_pool2d(descriptors.float(), coarse, coarse, ceil_mode=True), dim=1, eps=1e-6)
    ph, pw = pooled.shape[-2:]
    pooled = pooled.flatten(2)                                                            # [S, D, P]
    r = torch.arange(-cells, cells + 1, device=descriptors.device)
    for (i, j), m in matches.items():
        ratio = torch.full((len(m.xy_i),), float("nan"))
        vis = m.visible.nonzero()[:, 0]
        for s in range(0, len(vis), 1024):
            k = vis[s:s + 1024]
            q = m.xy_i[k].long()
            sim = descriptors[i][:, q[:, 1], q[:, 0]].T.float() @ pooled[j]                  # [n, P]
            best = sim.amax(-1)
            # the match's cell and its neighbours out (clamped at the border: those cells are neighbours too)
            bx = (m.xy_j[k, 0] / coarse).floor().long()
            by = (m.xy_j[k, 1] / coarse).floor().long()
            nx = (bx[:, None, None] + r[None, None, :]).clamp(0, pw - 1)
            ny = (by[:, None, None] + r[None, :, None]).clamp(0, ph - 1)
            sim.scatter_(1, (ny * pw + nx).reshape(len(k), -1), -2.0)
            ratio[k] = sim.amax(-1) / best.clamp_min(1e-6)
        m.ratio = ratio


@torch.no_grad()
def match_near(desc_i: Tensor, desc_j: Tensor, xy_i: Tensor, predicted: Tensor, temperature: float, *,
               window: int = 6, refine_radius: int = REFINE_RADIUS, sharpen: float = REFINE_SHARPEN,
               min_score: float = 0.5) -> PairMatches:
    """Guided matching: each query pixel xy_i [N, 2] of view i searched in view j only within `window` px of
    `predicted` [N, 2] (where the current cameras and depth say it lands; NaN: no prediction), refined by the
    soft-argmax as match_pair does. `visible`: a prediction inside the image, a best similarity >= min_score and a
    best pixel not on the window's border (a peak, not a slope leaving the window). `cycle` holds the distance
    from the prediction."""
    d, h, w = desc_j.shape
    xy_i = xy_i.long()
    q = desc_i[:, xy_i[:, 1], xy_i[:, 0]].T.contiguous()
    ok = torch.isfinite(predicted).all(-1)
    pr = torch.where(ok[:, None], predicted, torch.zeros_like(predicted))
    ok &= (pr[:, 0] >= 0) & (pr[:, 0] <= w - 1) & (pr[:, 1] >= 0) & (pr[:, 1] <= h - 1)
    centre = pr.round().long()
    flat_t = desc_j.reshape(d, -1).T.contiguous()

    def search(centre: Tensor, off: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        pos = centre[:, None, :] + off[None]
        inside = (pos[..., 0] >= 0) & (pos[..., 0] < w) & (pos[..., 1] >= 0) & (pos[..., 1] < h)
        pos = torch.stack([pos[..., 0].clamp(0, w - 1), pos[..., 1].clamp(0, h - 1)], -1)
        sim = _dots(flat_t, pos[..., 1] * w + pos[..., 0], q)
        sim = torch.where(inside, sim, torch.full_like(sim, -2.0))
        score, k = sim.max(-1)
        return pos[torch.arange(len(q)), k], score, k

    # every second pixel of the window, then every pixel around the best of those (a third of the work at 6 px)
    stride = 2 if window >= 4 else 1
    coarse_off = _window_offsets(window // stride, q.device) * stride
    best, _, k = search(centre, coarse_off)
    border = coarse_off[k].abs().amax(-1) >= (window // stride) * stride
    if stride > 1:
        best, score, _ = search(best, _window_offsets(stride - 1, q.device))
    else:
        _, score, _ = search(best, _window_offsets(0, q.device))
    xy_j = _soft_refine(lambda idx: _dots(flat_t, idx, q) * (sharpen / temperature), best, h, w, refine_radius)
    visible = ok & ~border & (score >= min_score)
    return PairMatches(xy_i.float(), xy_j, score, (xy_j - pr).norm(dim=-1), visible)


# ----------------------------------------------------------------------------- weights and descriptors

def default_match_weights() -> Path | None:
    """The shipped match head (beside the shipped model), or None when none is shipped."""
    from .weights import ASSETS

    for d in sorted(ASSETS.iterdir()) if ASSETS.is_dir() else []:
        if (d / MATCH_WEIGHTS).is_file():
            return d
    return None


def load_matcher(folder, model_config, device="cpu"):
    """The match head saved in `folder` (match_head.safetensors + match_head.json) for a model of
    `model_config` (a model.config.VGGTConfig); float32 in eval mode."""
    import json

    from safetensors.torch import load_file

    from model.match_head import MatchHead

    folder = Path(folder)
    wp, cp = folder / MATCH_WEIGHTS, folder / MATCH_CONFIG
    if not wp.is_file() or not cp.is_file():
        raise MatchError(f"{folder}: holds no match head ({MATCH_WEIGHTS} and {MATCH_CONFIG}); train one with "
                         "`distill train-match` or pass the folder that holds it")
    spec = json.loads(cp.read_text())
    head = MatchHead(model_config, dim=int(spec["dim"]), local=int(spec["local"]))
    state = {k: v.float() for k, v in load_file(str(wp)).items()}
    try:
        head.load_state_dict(state)
    except RuntimeError as exc:
        raise MatchError(f"{wp}: does not fit this model's config ({str(exc).splitlines()[0]}); pass the match "
                         "head trained with this model") from None
    return head.to(device).eval()


def _matcher_folder(weights, given=None) -> Path | None:
    from .weights import shipped_weights

    if given is not None:
        return Path(given)
    folder = Path(weights) if Path(weights).is_dir() else Path(weights).parent
    if (folder / MATCH_WEIGHTS).is_file():
        return folder
    shipped = shipped_weights()
    if shipped is not None and Path(shipped[0]).resolve() == Path(weights).resolve():
        return default_match_weights()
    return None


def has_matcher(weights, given=None) -> bool:
    """Whether find_matcher will find a match head for `weights` (without loading anything)."""
    return _matcher_folder(weights, given) is not None


def find_matcher(model, weights, given=None, device="cpu"):
    """The match head for `model` loaded from `weights`: the folder `given`, else the weights' own folder when it
    holds one, else the shipped head when `weights` are the shipped weights; None when there is none."""
    folder = _matcher_folder(weights, given)
    return None if folder is None else load_matcher(folder, model.config, device)


def save_matcher(head, folder) -> Path:
    """Write `head` to folder/match_head.safetensors (float16) + match_head.json, atomically."""
    import json

    from safetensors.torch import save_file

    from .fsio import atomic_text, atomic_write

    folder = Path(folder)
    state = {k: v.detach().to("cpu", torch.float16).contiguous() for k, v in head.state_dict().items()}
    atomic_write(folder / MATCH_WEIGHTS, lambda p: save_file(state, str(p)))
    atomic_text(folder / MATCH_CONFIG, json.dumps({"dim": head.dim, "local": head.local_channels}, indent=2) + "\n")
    return folder


def aggregator_layers(model, images: Tensor) -> list:
    """The aggregator's layers of images [B, S, 3, H, W] as the match head reads them (the model's DPT layers)."""
    keep = set(model.config.dpt_layers)
    return model.aggregator(images, keep=keep)


def describe(model, head, images: Tensor) -> Tensor:
    """Descriptors [S, D, H, W] of images [S, 3, H, W] in [0, 1] (no gradients)."""
    with torch.no_grad():
        x = images[None].to(next(head.parameters()).device)
        layers = aggregator_layers(model, x)
        return head(layers, x, model.aggregator.patch_start_idx)[0]


# ----------------------------------------------------------------------------- evaluation

DELTAS = (1, 2, 4, 8)


def _sift_pairs(images: Tensor, seed: int) -> dict:
    """SIFT keypoints (pycolmap's extractor, on the CPU) and mutual nearest matches with Lowe's ratio test (0.8),
    for every ordered pair (i < j): {(i, j): (xy_i [M, 2], xy_j [M, 2])} in OpenCV pixels."""
    import numpy as np
    import pycolmap

    opts = pycolmap.FeatureExtractionOptions()
    opts.sift.max_num_features = 2048
    level = pycolmap.logging.minloglevel
    pycolmap.logging.minloglevel = 3  # COLMAP's "creating SIFT extractor" lines are not this tool's output
    try:
        ex = pycolmap.Sift(opts, device=pycolmap.Device.cpu)
    finally:
        pycolmap.logging.minloglevel = level
    feats = []
    for img in images:
        gray = np.ascontiguousarray(img.permute(1, 2, 0).numpy() @ np.array([0.299, 0.587, 0.114]), np.float32)
        kp, desc = ex.extract(gray)
        feats.append((torch.as_tensor(kp[:, :2] - 0.5, dtype=torch.float32), torch.as_tensor(desc, dtype=torch.float32)))
    out = {}
    for i in range(len(feats)):
        for j in range(i + 1, len(feats)):
            (ki, di), (kj, dj) = feats[i], feats[j]
            if len(ki) < 2 or len(kj) < 2:
                out[(i, j)] = (torch.zeros(0, 2), torch.zeros(0, 2))
                continue
            di, dj = F.normalize(di, dim=-1), F.normalize(dj, dim=-1)
            dist = torch.cdist(di, dj)
            two, nn_ = dist.topk(2, dim=1, largest=False)
            back = dist.argmin(0)
            ok = (two[:, 0] < 0.8 * two[:, 1]) & (back[nn_[:, 0]] == torch.arange(len(ki)))
            out[(i, j)] = (ki[ok], kj[nn_[ok, 0]])
    return out


@dataclass
class MatchTable:
    rows: dict           # method -> {"d1".."d8": %, "vis_acc": %, "queries": n, ...}
    pairs: int

    def markdown(self) -> str:
        head = "| method | " + " | ".join(f"< {d} px" for d in DELTAS) + " | visibility acc. | points scored |"
        lines = [head, "|---" * (len(DELTAS) + 3) + "|"]
        for m, r in self.rows.items():
            cells = [f"{r[f'd{d}']:.1f}" for d in DELTAS]
            vis = f"{r['vis_acc']:.1f}" if math.isfinite(r.get("vis_acc", float("nan"))) else "-"
            lines.append(f"| {m} | " + " | ".join(cells) + f" | {vis} | {r['points']} |")
        return "\n".join(lines)


@torch.no_grad()
def evaluate_matches(model, head, data_path, *, views: int = 8, step: int = 4, max_scenes: int = 0,
                     sift: bool = True, progress: bool = True, seed: int = 0) -> MatchTable:
    """δ (share of queries within 1, 2, 4, 8 px of the truth) over every ordered pair (i, j) of the first `views`
    views of each scene, for grid queries (every `step` px) of view i visible in view j; visibility accuracy of the
    cycle check over every grid query with depth. SIFT (`sift`) is scored on the same pairs: the share of its
    mutual ratio-test matches (i < j) whose keypoint in i has a visible truth in j within δ of it."""
    from tqdm import tqdm

    from .data.sampling import load_scenes, make_sample

    scenes = load_scenes(Path(data_path), model.config.patch_size, max_scenes)
    err_m, vis_pred, vis_true, err_s = [], [], [], []
    n_pairs = 0
    for si, scene in enumerate(tqdm(scenes, desc="eval-matches", unit="scene", disable=not progress)):
        S = min(views, scene.images.shape[0])
        s = make_sample(scene, list(range(S)), S)
        desc = describe(model, head, s["images"])
        h, w = desc.shape[-2:]
        grid = pixel_grid(h, w, step)
        t = float(head.temperature)
        for i in range(S):
            has = _nearest(s["depth"][i], grid) > 0
            q = grid[has]
            for j in range(S):
                if i == j:
                    continue
                xy_true, vis = exact_matches(s["depth"][i], s["depth"][j], s["K"][i], s["K"][j],
                                             s["cam_from_world"][i], s["cam_from_world"][j], q)
                m = match_pair(desc[i], desc[j], q, t)
                err_m.append((m.xy_j - xy_true).norm(dim=-1)[vis])
                vis_pred.append(m.visible)
                vis_true.append(vis)
                n_pairs += 1
        if sift:
            for (i, j), (ki, kj) in _sift_pairs(s["images"], seed + si).items():
                if len(ki) == 0:
                    continue
                xy_true, vis = exact_matches(s["depth"][i], s["depth"][j], s["K"][i], s["K"][j],
                                             s["cam_from_world"][i], s["cam_from_world"][j], ki)
                e = (kj - xy_true).norm(dim=-1)
                err_s.append(torch.where(vis, e, torch.full_like(e, float("inf"))))
    rows = {}
    e = torch.cat(err_m) if err_m else torch.zeros(0)
    vp, vt = torch.cat(vis_pred), torch.cat(vis_true)
    rows["learned descriptors (grid queries visible in both views)"] = {
        **{f"d{d}": 100 * float((e <= d).float().mean()) if e.numel() else float("nan") for d in DELTAS},
        "vis_acc": 100 * float((vp == vt).float().mean()), "points": int(e.numel())}
    if sift:
        es = torch.cat(err_s) if err_s else torch.zeros(0)
        rows["SIFT (its own matches; share correct)"] = {
            **{f"d{d}": 100 * float((es <= d).float().mean()) if es.numel() else float("nan") for d in DELTAS},
            "vis_acc": float("nan"), "points": int(es.numel())}
    return MatchTable(rows, n_pairs)
