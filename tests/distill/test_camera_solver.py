"""Exact correspondences, the matcher and the camera solver, on rendered views whose truth is known.

The solver is tested apart from any training: "ideal" descriptors are random Fourier features of each pixel's true
world point, so the most similar pixel of another view is the one that sees the nearest surface point. With them
the solver must recover the true cameras; with wrong intrinsics, bundle adjustment must bring the focal back."""
import math

import pytest
import torch

from distill.camera_solver import SolverError, SolverSettings, solve_cameras
from distill.correspondence import exact_matches, match_loss, match_pair, pixel_grid
from distill.geometry import unproject
from distill.geometry_eval import pose_metrics, relative_pose_errors

SIZE = 112


@pytest.fixture(scope="module")
def views():
    from renderers import Camera, GLRenderer

    from distill._synthetic import box_over_ground

    scene = box_over_ground(texture_size=128)
    # a 40-degree arc: the first five of 36 views on a circle
    cams = Camera.orbit(36, 4.5, elevation_deg=35.0, target=(0.0, 0.0, 0.5), fov_x_deg=55.0, width=SIZE,
                        height=SIZE)[[0, 1, 2, 3, 4]]
    res = GLRenderer(supersample=1).render(scene, cams)
    depth = torch.where(res.mask, res.depth, torch.zeros_like(res.depth))
    return cams, depth


def _ideal_descriptors(cams, depth, dim=64, seed=0):
    g = torch.Generator().manual_seed(seed)
    B = torch.randn(3, dim // 2, generator=g) * 6.0
    X = unproject(depth, cams)                                            # [S, H, W, 3]
    phase = X @ B
    d = torch.cat([phase.sin(), phase.cos()], -1)
    d = torch.nn.functional.normalize(d, dim=-1)
    d = torch.where((depth > 0)[..., None], d, torch.zeros_like(d))
    return d.permute(0, 3, 1, 2).contiguous()


def test_exact_matches_project_the_same_world_point_and_hide_what_is_occluded(views):
    cams, depth = views
    grid = pixel_grid(SIZE, SIZE, 4)
    xy_j, vis = exact_matches(depth[0], depth[2], cams.K[0], cams.K[2], cams.cam_from_world[0],
                              cams.cam_from_world[2], grid)
    assert 0.2 < vis.float().mean() < 1.0
    X = unproject(depth, cams)
    u, v = grid[:, 0].long(), grid[:, 1].long()
    Xi = X[0, v, u][vis]
    # the world point under the matched pixel of view 2 is the same point (to the pixel's footprint)
    uj, vj = xy_j[vis, 0].round().long(), xy_j[vis, 1].round().long()
    Xj = X[2, vj, uj]
    dist = (Xi - Xj).norm(dim=-1)
    assert float(dist.median()) < 0.02
    # swapping the roles gives the inverse map
    back, vis_b = exact_matches(depth[2], depth[0], cams.K[2], cams.K[0], cams.cam_from_world[2],
                                cams.cam_from_world[0], xy_j[vis].round())
    assert float((back[vis_b] - grid[vis][vis_b]).norm(dim=-1).median()) < 1.0


def test_match_pair_recovers_a_known_shift_to_subpixel():
    g = torch.Generator().manual_seed(1)
    d = torch.nn.functional.normalize(torch.randn(16, 40, 50, generator=g), dim=0)
    d = torch.nn.functional.avg_pool2d(d[None], 3, 1, 1)[0]               # smooth: a soft-argmax has a slope
    d = torch.nn.functional.normalize(d, dim=0)
    shifted = torch.roll(d, shifts=(3, 5), dims=(1, 2))                   # j(x + 5, y + 3) = i(x, y)
    q = pixel_grid(40, 50, 5)
    q = q[(q[:, 0] < 44) & (q[:, 1] < 36) & (q[:, 0] > 2) & (q[:, 1] > 2)]
    m = match_pair(d, shifted, q, temperature=0.05)
    err = (m.xy_j - (q + torch.tensor([5.0, 3.0]))).norm(dim=-1)
    assert float(err.max()) < 0.5
    assert bool(m.visible.all())


def test_match_loss_is_lower_for_the_true_match_and_has_gradients():
    g = torch.Generator().manual_seed(2)
    d = torch.nn.functional.normalize(torch.randn(8, 20, 20, generator=g), dim=0).requires_grad_(True)
    q = pixel_grid(20, 20, 4)
    t = torch.tensor(0.1)
    right, _ = match_loss(d, d, q, q, t)
    wrong, _ = match_loss(d, d, q, (q + 3).clamp(max=19), t)
    assert float(right.detach()) < float(wrong.detach())
    right.backward()
    assert torch.isfinite(d.grad).all() and float(d.grad.abs().sum()) > 0


def _auc30(E, E_true):
    r, t = relative_pose_errors(E.double(), E_true.double())
    return pose_metrics(r, t)["auc30"], float(r.max())


def test_solver_recovers_the_cameras_from_ideal_descriptors(views):
    cams, depth = views
    desc = _ideal_descriptors(cams, depth)
    E_true = cams.cam_from_world
    rel = torch.cat([E_true, torch.tensor([[[0, 0, 0, 1.0]]]).expand(5, 1, 4)], 1)
    rel = (rel @ torch.linalg.inv(rel[0]))[:, :3]
    head = torch.eye(3, 4).repeat(5, 1, 1)                               # a head that knows nothing
    sol = solve_cameras(desc, depth, cams.K, head, temperature=0.05,
                        settings=SolverSettings(refine_focal=False, guided=(6, 3)))
    assert sol.source[0] == "reference" and sol.solved == 5, sol.source
    auc, worst = _auc30(sol.cam_from_world, rel)
    assert auc > 90 and worst < 2.0, (auc, worst)
    # the frame is the first camera's at the depth's scale: the camera centres match the truth's
    c_sol = -(sol.cam_from_world[:, :, :3].transpose(1, 2) @ sol.cam_from_world[:, :, 3:])[..., 0]
    c_true = -(rel[:, :, :3].transpose(1, 2) @ rel[:, :, 3:])[..., 0]
    assert float((c_sol - c_true).norm(dim=-1).max()) < 0.05 * float(c_true.norm(dim=-1).max())
    assert [s.name for s in sol.stages] == ["head", "match", "pnp", "guided 6 px", "ba", "guided 3 px", "ba"]


def test_bundle_adjustment_brings_a_wrong_focal_back(views):
    cams, depth = views
    desc = _ideal_descriptors(cams, depth)
    K_wrong = cams.K.clone()
    K_wrong[:, 0, 0] *= 1.15
    K_wrong[:, 1, 1] *= 1.15
    head = torch.eye(3, 4).repeat(5, 1, 1)
    sol = solve_cameras(desc, depth, K_wrong, head, temperature=0.05, settings=SolverSettings(guided=(6, 3)))
    f_err = (sol.K[:, 0, 0] / cams.K[:, 0, 0] - 1).abs()
    assert float(f_err.max()) < 0.06, f_err        # from 15 % off
    no_ba = solve_cameras(desc, depth, K_wrong, head, temperature=0.05, settings=SolverSettings(bundle_adjust=False))
    rel = torch.cat([cams.cam_from_world, torch.tensor([[[0, 0, 0, 1.0]]]).expand(5, 1, 4)], 1)
    rel = (rel @ torch.linalg.inv(rel[0]))[:, :3]
    assert _auc30(sol.cam_from_world, rel)[1] <= _auc30(no_ba.cam_from_world, rel)[1] + 0.1
    # intrinsics the user gives are held, not refined (the right focal length stays right)
    from distill.camera_solver import given_intrinsics_settings
    held = solve_cameras(desc, depth, cams.K, head, temperature=0.05, settings=given_intrinsics_settings())
    assert torch.equal(held.K, cams.K.float()) and held.solved == 5
    assert _auc30(held.cam_from_world, rel)[0] > 90


def test_free_track_depths_undo_a_depth_shape_error(views):
    """Depth with a smooth shape error (each view's depth times 1 + 0.1 (a x + b y + c x y), x and y in [-1, 1]
    across the image), as a depth head's errors are: anchoring every track in it bends the poses and the focal
    lengths; the tracks' depths free along their rays (`ray_sigma`) undo most of it."""
    cams, depth = views
    desc = _ideal_descriptors(cams, depth)
    rel = torch.cat([cams.cam_from_world, torch.tensor([[[0, 0, 0, 1.0]]]).expand(5, 1, 4)], 1)
    rel = (rel @ torch.linalg.inv(rel[0]))[:, :3]
    yy, xx = torch.meshgrid(torch.linspace(-1, 1, SIZE), torch.linspace(-1, 1, SIZE), indexing="ij")
    c = torch.randn(5, 3, generator=torch.Generator().manual_seed(0))
    bent = depth * (1 + 0.1 * (c[:, 0, None, None] * xx + c[:, 1, None, None] * yy + c[:, 2, None, None] * xx * yy))
    head = torch.eye(3, 4).repeat(5, 1, 1)
    got = {}
    for rs in (0.0, 0.2):
        sol = solve_cameras(desc, bent, cams.K, head, 0.05,
                            SolverSettings(ray_sigma=rs, focal_sigma=0.2, depth_weight=10.0))
        got[rs] = _auc30(sol.cam_from_world, rel)[0], float((sol.K[:, 0, 0] / cams.K[:, 0, 0] - 1).abs().max())
    # measured: AUC@30 67.3 -> 94.0, worst focal length 15.9 % -> 2.9 % off
    assert got[0.0][1] > 0.1 and got[0.0][0] < 80, got          # the shape error matters ...
    assert got[0.2][0] > 90 and got[0.2][1] < 0.06, got         # ... and the free track depths undo it


def test_solved_depth_scales_undo_a_scale_error_between_the_views(views):
    """VGGT's depth of each view is right only up to a scale of its own (the tiny model's views are 22 % apart,
    median): the solver gives the factor that puts each view's depth onto the solved points, the reference view's
    1, and the cameras at the reference view's scale."""
    cams, depth = views
    desc = _ideal_descriptors(cams, depth)
    rel = torch.cat([cams.cam_from_world, torch.tensor([[[0, 0, 0, 1.0]]]).expand(5, 1, 4)], 1)
    rel = (rel @ torch.linalg.inv(rel[0]))[:, :3]
    off = torch.tensor([1.0, 1.3, 0.75, 1.2, 0.85])
    sol = solve_cameras(desc, depth * off[:, None, None], cams.K, torch.eye(3, 4).repeat(5, 1, 1), 0.05)
    assert _auc30(sol.cam_from_world, rel)[0] > 90
    assert sol.depth_scales[0] == 1.0
    assert float((sol.depth_scales * off - 1).abs().max()) < 0.03, sol.depth_scales * off
    # the translations at the reference view's (true) scale
    t, t_true = sol.cam_from_world[1:, :, 3].norm(dim=-1), rel[1:, :, 3].norm(dim=-1)
    assert float((t / t_true - 1).abs().max()) < 0.03, t / t_true


def test_solver_bad_input_is_refused_or_falls_back_by_name(views):
    cams, depth = views
    desc = _ideal_descriptors(cams, depth)
    head = torch.eye(3, 4).repeat(5, 1, 1)
    with pytest.raises(SolverError, match="at least 2 views"):
        solve_cameras(desc[:1], depth[:1], cams.K[:1], head[:1], 0.05)
    with pytest.raises(SolverError, match="must describe"):
        solve_cameras(desc, depth[:3], cams.K, head, 0.05)
    # all-black frames: no depth-backed match anywhere, every view but the reference falls back to the head
    black = torch.zeros_like(desc)
    sol = solve_cameras(black, torch.zeros_like(depth), cams.K, head, 0.05)
    assert sol.source == ["reference"] + ["head"] * 4 and torch.isfinite(sol.cam_from_world).all()
    assert sol.warnings and "keep the camera head's pose" in sol.warnings[0]
    # a view that shares nothing with the others: its descriptors are noise
    g = torch.Generator().manual_seed(3)
    odd = desc.clone()
    odd[4] = torch.nn.functional.normalize(torch.randn(odd[4].shape, generator=g), dim=0)
    sol = solve_cameras(odd, depth, cams.K, head, 0.05)
    assert sol.source[4] == "head" and all(s != "head" for s in sol.source[:4]), sol.source
    assert torch.isfinite(sol.cam_from_world).all()
    # two identical views: the second is solved at the first one's pose
    same = solve_cameras(desc[[0, 0]], depth[[0, 0]], cams.K[[0, 0]], head[:2], 0.05)
    assert same.solved == 2 and torch.isfinite(same.cam_from_world).all()
    assert float(same.cam_from_world[1, :, 3].norm()) < 0.05 and math.isclose(
        float(torch.linalg.det(same.cam_from_world[1, :, :3])), 1.0, abs_tol=1e-3)


def test_depth_ba_jacobian_agrees_with_central_differences():
    from distill.camera_solver import _DepthBA

    g = torch.Generator().manual_seed(4)
    S, n = 3, 40
    K = torch.tensor([[60.0, 0, 31.5], [0, 63.0, 31.5], [0, 0, 1]], dtype=torch.float64).repeat(S, 1, 1)
    K[1, 0, 0], K[1, 1, 1] = 55.0, 57.0
    R = torch.linalg.qr(torch.eye(3, dtype=torch.float64) + 0.1 * torch.randn(S, 3, 3, generator=g,
                                                                              dtype=torch.float64))[0]
    R = R * torch.sign(torch.linalg.det(R))[:, None, None]
    E = torch.cat([R, 0.3 * torch.randn(S, 3, 1, generator=g, dtype=torch.float64)], -1)
    obs = {"a": torch.randint(0, S, (n,), generator=g), "q": 64 * torch.rand(n, 2, generator=g, dtype=torch.float64),
           "p": 64 * torch.rand(n, 2, generator=g, dtype=torch.float64),
           "za": 3 + torch.rand(n, generator=g, dtype=torch.float64),
           "zb": torch.where(torch.rand(n, generator=g) > 0.3, 3 + torch.rand(n, generator=g, dtype=torch.float64),
                             torch.zeros(n, dtype=torch.float64))}
    obs["b"] = (obs["a"] + torch.randint(1, S, (n,), generator=g)) % S
    ba = _DepthBA(K, E, obs, depth_weight=7.0)
    ba.s = torch.tensor([1.0, 1.1, 0.9], dtype=torch.float64)
    J = ba.jacobian().reshape(3 * n, S * 8)
    h = 1e-6
    num = torch.zeros_like(J)
    for k in range(S * 8):
        d = torch.zeros(S * 8, dtype=torch.float64)
        d[k] = h
        plus = ba.residuals(ba.step(d.reshape(S, 8))).reshape(-1)
        minus = ba.residuals(ba.step(-d.reshape(S, 8))).reshape(-1)
        num[:, k] = (plus - minus) / (2 * h)
    assert torch.allclose(J, num, rtol=1e-5, atol=1e-6), float((J - num).abs().max())
    # the tracks' log-depth offsets (free points along their anchor rays): 12 tracks shared by the observations
    track = torch.randint(0, 12, (n,), generator=g)
    ba = _DepthBA(K, E, obs, depth_weight=7.0, track=track)
    ba.s = torch.tensor([1.0, 1.1, 0.9], dtype=torch.float64)
    ba.delta = 0.1 * torch.randn(12, generator=g, dtype=torch.float64)
    jt = ba.track_columns(ba.jacobian())                                  # [3, n]: d r_k / d delta[track[k]]
    zero = torch.zeros(S, 8, dtype=torch.float64)
    for k in range(12):
        d = torch.zeros(12, dtype=torch.float64)
        d[k] = h
        num = (ba.residuals(ba.step(zero, d)) - ba.residuals(ba.step(zero, -d))) / (2 * h)   # [3, n]
        mine = track == k
        assert torch.allclose(jt[:, mine], num[:, mine], rtol=1e-5, atol=1e-6)
        assert float(num[:, ~mine].abs().sum()) < 1e-9         # an offset moves its own track alone


def test_trust_warnings_name_fallbacks_and_a_disagreeing_head():
    from distill.camera_solver import SolvedCameras, trust_warnings

    sol = SolvedCameras(torch.eye(3).repeat(3, 1, 1), torch.eye(3, 4).repeat(3, 1, 1), ["reference", "ba", "head"],
                        [0, 40, 0], 0.8, warnings=["the solver could not pose view(s) 2"])
    sol.head_disagreement_deg, sol.head_translation_disagreement_deg = 3.0, 70.0
    w = trust_warnings(sol)
    assert any("could not pose view(s) 2" in x for x in w)
    assert any("view(s) 1 were posed on fewer than 60" in x for x in w)
    assert any("disagree" in x and "translation direction 70 deg" in x for x in w)
    sol = SolvedCameras(torch.eye(3).repeat(2, 1, 1), torch.eye(3, 4).repeat(2, 1, 1), ["reference", "ba"], [0, 500],
                        0.5)
    sol.head_disagreement_deg, sol.head_translation_disagreement_deg = 2.0, 5.0
    assert trust_warnings(sol) == []


def _reference_search(q, desc, coarse, margin):
    """The batched matcher's search written plainly, one query at a time: the best pooled cell, then the best
    full-resolution pixel of that cell and `margin` pixels around it (clamped to the image)."""
    d, h, w = desc.shape
    pooled = torch.nn.functional.normalize(torch.nn.functional.avg_pool2d(desc[None], coarse, coarse,
                                                                          ceil_mode=True)[0], dim=0, eps=1e-6)
    pw = pooled.shape[-1]
    out = []
    for x in q:
        cell = int((x @ pooled.reshape(d, -1)).argmax())
        cx, cy = (cell % pw) * coarse, (cell // pw) * coarse
        best, arg = -9.0, None
        for dy in range(-margin, coarse + margin):
            for dx in range(-margin, coarse + margin):
                u, v = min(max(cx + dx, 0), w - 1), min(max(cy + dy, 0), h - 1)
                s = float(x @ desc[:, v, u])
                if s > best:
                    best, arg = s, (u, v)
        out.append(arg)
    return torch.tensor(out)


@pytest.mark.parametrize("coarse,margin,size", [(4, 1, (30, 37)), (2, 1, (28, 28)), (3, 2, (25, 31))])
def test_batched_matcher_agrees_with_a_plain_search_and_match_pair(coarse, margin, size):
    from distill.correspondence import REFINE_RADIUS, match_views_batched

    g = torch.Generator().manual_seed(coarse * 10 + margin)
    h, w = size
    desc = torch.nn.functional.normalize(torch.randn(3, 8, h, w, generator=g), dim=1)
    desc = torch.nn.functional.normalize(torch.nn.functional.avg_pool2d(desc, 3, 1, 1), dim=1)
    queries = [pixel_grid(h, w, 3) for _ in range(3)]
    pairs = [(0, 1), (0, 2), (2, 1), (1, 0)]
    got = match_views_batched(desc, queries, pairs, 0.05, coarse=coarse, margin=margin)
    for i, j in pairs:
        xy = queries[i].long()
        q = desc[i][:, xy[:, 1], xy[:, 0]].T
        ref = _reference_search(q, desc[j], coarse, margin)
        m = got[(i, j)]
        # the sub-pixel match lies within the soft-argmax window of the plain search's best pixel
        assert float((m.xy_j - ref.float()).abs().amax()) <= REFINE_RADIUS + 1e-6
        ref_back = _reference_search(desc[j][:, ref[:, 1], ref[:, 0]].T, desc[i], coarse, margin)
        assert torch.allclose(m.cycle, (ref_back.float() - xy.float()).norm(dim=-1), atol=1e-5)
        assert torch.allclose(m.score, (q * desc[j][:, ref[:, 1], ref[:, 0]].T).sum(-1), atol=1e-5)
    # a known shift comes back to sub-pixel, as match_pair's exhaustive search finds it, where the pooled search
    # finds the right cell (on random descriptors pooling loses more than on learned ones: most of the queries)
    d = torch.nn.functional.normalize(torch.randn(16, h, w, generator=g), dim=0)
    d = torch.nn.functional.normalize(torch.nn.functional.avg_pool2d(d[None], 3, 1, 1)[0], dim=0)
    shifted = torch.roll(d, shifts=(2, 3), dims=(1, 2))
    q = pixel_grid(h, w, 4)
    q = q[(q[:, 0] > 4) & (q[:, 0] < w - 8) & (q[:, 1] > 4) & (q[:, 1] < h - 6)]
    both = match_views_batched(torch.stack([d, shifted]), [q, q], [(0, 1)], 0.05, coarse=coarse, margin=margin)
    one = match_pair(d, shifted, q, temperature=0.05)
    truth = q + torch.tensor([3.0, 2.0])
    assert float((one.xy_j - truth).norm(dim=-1).max()) < 0.5
    ok = (both[(0, 1)].xy_j - truth).norm(dim=-1) < 0.5
    assert float(ok.float().mean()) >= 0.6, float(ok.float().mean())   # 0.77-1.0 at these seeds
    assert torch.allclose(both[(0, 1)].xy_j[ok], one.xy_j[ok], atol=1e-5)


def test_two_level_argmax_is_argmax_with_its_ties_and_padding():
    from distill.correspondence import _argmax_last

    g = torch.Generator().manual_seed(3)
    for n in (10, 64, 65, 1000, 1024, 3969):
        x = torch.randn(5, 3, n, generator=g)
        x[0, 0] = 1.0                                   # all tied: the first
        x[1, 1, n // 2:] = 50.0                         # a tie across blocks: the first of them
        assert torch.equal(_argmax_last(x), x.argmax(-1)), n


def test_ratio_test_flags_the_rivals_of_a_repeated_texture():
    """A texture that nearly repeats every 16 px (as a checkerboard's squares do) passes the cycle check, which
    cannot see the rivals one period away; the ratio test sees them: second_best_ratio near 1 there, and well
    under it on a texture that does not repeat."""
    from distill.correspondence import match_views_batched, second_best_ratio

    g = torch.Generator().manual_seed(5)
    h = w = 64
    yx = torch.stack(torch.meshgrid(torch.arange(h, dtype=torch.float32), torch.arange(w, dtype=torch.float32),
                                    indexing="ij"), -1)
    phase = yx @ (0.25 * torch.randn(2, 16, generator=g))                   # smooth, and unique over the image
    unique = torch.nn.functional.normalize(torch.cat([phase.sin(), phase.cos()], -1), dim=-1).permute(2, 0, 1)
    # the tile repeated, and a little of the unique texture on it (the true match still wins, by a little)
    periodic = torch.nn.functional.normalize(unique[:, :16, :16].repeat(1, h // 16, w // 16) + 0.15 * unique, dim=0)
    q = pixel_grid(h, w, 4)
    q = q[(q[:, 0] >= 8) & (q[:, 0] < w - 8) & (q[:, 1] >= 8) & (q[:, 1] < h - 8)]
    for desc, lo, hi in ((unique, 0.0, 0.9), (periodic, 0.97, 1.0 + 1e-5)):
        shifted = torch.roll(desc, shifts=(1, 2), dims=(1, 2))
        m = match_views_batched(torch.stack([desc, shifted]), [q, q], [(0, 1)], 0.05)
        second_best_ratio(torch.stack([desc, shifted]), m)
        r = m[(0, 1)].ratio[m[(0, 1)].visible]
        assert len(r) > 0.25 * len(q) and torch.isfinite(r).all()
        assert lo <= float(r.median()) <= hi, (float(r.median()), lo, hi)
    assert torch.isnan(m[(0, 1)].ratio[~m[(0, 1)].visible]).all()


def test_off_plane_finds_what_stands_off_the_ground_and_the_rival_pnp_runs(views):
    """The rival PnP's tie-break (off by default, a setting): the dominant plane's RANSAC marks what stands off it,
    and with the rival on the solver still recovers the cameras of a scene that has no symmetric twin."""
    import numpy as np

    from distill.camera_solver import _off_plane

    rng = np.random.default_rng(0)
    ground = np.c_[rng.uniform(-1, 1, (300, 2)), rng.normal(0, 0.002, 300)]
    box = np.c_[rng.uniform(-0.2, 0.2, (40, 2)), rng.uniform(0.2, 0.6, 40)]
    off = _off_plane(np.r_[ground, box], 0.02, seed=1)
    assert not off[:300].any() and off[300:].all()
    cams, depth = views
    desc = _ideal_descriptors(cams, depth)
    rel = torch.cat([cams.cam_from_world, torch.tensor([[[0, 0, 0, 1.0]]]).expand(5, 1, 4)], 1)
    rel = (rel @ torch.linalg.inv(rel[0]))[:, :3]
    sol = solve_cameras(desc, depth, cams.K, torch.eye(3, 4).repeat(5, 1, 1), 0.05,
                        SolverSettings(rival_share=0.5, refine_focal=False))
    assert sol.solved == 5 and _auc30(sol.cam_from_world, rel)[0] > 90
