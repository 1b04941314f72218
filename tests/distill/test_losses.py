"""distill.losses: values, guards (empty masks, constant images, conf -> inf) and float64 gradchecks."""
import pytest
import torch
from torch.autograd import gradcheck

from distill import losses as L
from distill.errors import DistillError


def _img(b=2, h=12, w=12, seed=0, dtype=torch.float64):
    g = torch.Generator().manual_seed(seed)
    return torch.rand(b, 3, h, w, generator=g, dtype=dtype)


def test_consistency_zero_for_identical_and_positive_otherwise():
    x = _img(dtype=torch.float32)
    mask = torch.ones(2, 12, 12, dtype=torch.bool)
    assert L.consistency(x, x, mask).item() == pytest.approx(0.0, abs=1e-5)
    assert L.consistency(x, _img(seed=1, dtype=torch.float32), mask).item() > 0.1


def test_consistency_only_counts_masked_pixels():
    x, y = _img(dtype=torch.float32), _img(seed=1, dtype=torch.float32)
    mask = torch.zeros(2, 1, 12, 12)
    mask[..., :6] = 1
    y2 = y.clone()
    y2[..., 9:] = 0.5  # far from the mask: outside the SSIM window's reach (window 7 -> radius 3)
    a = L.consistency(x, y, mask, ssim_weight=0.0)
    b = L.consistency(x, y2, mask, ssim_weight=0.0)
    assert a.item() == pytest.approx(b.item(), abs=1e-7)
    assert L.consistency(x, y, mask).item() == pytest.approx(L.consistency(x, y2, mask).item(), abs=1e-6)


@pytest.mark.parametrize("fn", ["consistency", "photometric"])
def test_empty_mask_and_constant_images_are_finite(fn):
    x = torch.full((2, 3, 12, 12), 0.5, requires_grad=True)
    y = torch.full((2, 3, 12, 12), 0.5)
    if fn == "consistency":
        loss = L.consistency(x, y, torch.zeros(2, 12, 12, dtype=torch.bool))
        assert loss.item() == 0.0
    else:
        loss = L.photometric(x, y)
        assert loss.item() == pytest.approx(0.0, abs=1e-6)
    loss.backward()
    assert torch.isfinite(x.grad).all()
    z = torch.zeros(2, 3, 12, 12, requires_grad=True)  # constant black vs constant white: SSIM finite
    loss = L.consistency(z, torch.ones(2, 3, 12, 12), None)
    loss.backward()
    assert torch.isfinite(loss) and torch.isfinite(z.grad).all()


def test_shape_errors_name_the_input():
    with pytest.raises(DistillError, match="mask"):
        L.consistency(_img(), _img(), torch.ones(2, 5, 5))
    with pytest.raises(DistillError, match="generated"):
        L.consistency(_img()[0], _img()[0], None)
    with pytest.raises(DistillError, match="SSIM window"):
        L.photometric(_img(h=4, w=4), _img(h=4, w=4))


def test_gradcheck_consistency_and_photometric():
    x = _img(b=1, h=8, w=8).requires_grad_()
    y = _img(b=1, h=8, w=8, seed=3)
    mask = (torch.rand(1, 8, 8, generator=torch.Generator().manual_seed(2)) > 0.3).double()
    assert gradcheck(lambda a: L.consistency(a, y, mask, ssim_window=5), (x,))
    assert gradcheck(lambda a: L.photometric(a, y, ssim_window=5), (x,))


def test_depth_agreement_is_scale_aware_and_guarded():
    t = torch.rand(2, 4, 6, dtype=torch.float64) + 0.5
    t[0, 0, 0] = 0.0  # no hit: never counts
    assert L.depth_agreement(t * 2, t).item() == pytest.approx(torch.log(torch.tensor(2.0)).item())
    p = torch.zeros_like(t, requires_grad=True)  # prediction 0: log guarded
    loss = L.depth_agreement(p, t, torch.ones_like(t, dtype=torch.bool))
    loss.backward()
    assert torch.isfinite(loss) and torch.isfinite(p.grad).all()
    empty = L.depth_agreement(t, torch.zeros_like(t))
    assert empty.item() == 0.0
    pd = (t + 0.3).clone().requires_grad_()
    conf = torch.rand_like(t)
    assert gradcheck(lambda a: L.depth_agreement(a, t, None, conf), (pd,))


def _pose_list(n=3, seed=0):
    g = torch.Generator().manual_seed(seed)
    return [torch.randn(2, 3, 9, generator=g, dtype=torch.float64, requires_grad=True) for _ in range(n)]


def test_camera_loss_gamma_weights_the_last_iteration_most():
    gt = torch.zeros(2, 3, 9, dtype=torch.float64)
    preds = [torch.zeros_like(gt) for _ in range(3)]
    preds[0] = preds[0] + 1.0  # only the first iteration is wrong: weight gamma^2 / 3
    out = L.camera_loss(preds, gt, gamma=0.5)
    assert out["loss_T"].item() == pytest.approx(0.25 / 3)
    assert out["loss_camera"].item() == pytest.approx((0.25 / 3) * (1 + 1 + 0.5))
    preds = [torch.zeros_like(gt) for _ in range(2)] + [gt + 1.0]
    assert L.camera_loss(preds, gt, gamma=0.5)["loss_R"].item() == pytest.approx(1 / 3)
    valid = torch.zeros(2, 3, dtype=torch.bool)
    assert L.camera_loss(preds, gt, valid)["loss_camera"].item() == 0.0


def test_gradcheck_camera_loss():
    preds = _pose_list()
    gt = torch.randn(2, 3, 9, dtype=torch.float64)
    assert gradcheck(lambda *p: L.camera_loss(list(p), gt)["loss_camera"], tuple(preds))


def _dense(seed=0, ch=1):
    g = torch.Generator().manual_seed(seed)
    shape = (1, 2, 5, 6)
    pred = torch.rand(*shape, ch, generator=g, dtype=torch.float64) + 0.5
    conf = 1 + torch.rand(*shape, generator=g, dtype=torch.float64)
    gt = torch.rand(*shape, ch, generator=g, dtype=torch.float64) + 0.5
    mask = torch.rand(*shape, generator=g) > 0.2
    return pred, conf, gt, mask


def test_gradcheck_depth_and_points_losses():
    pred, conf, gt, mask = _dense()
    assert gradcheck(lambda p, c: L.depth_loss(p, c, gt, mask)["loss_depth"],
                     (pred.requires_grad_(), conf.requires_grad_()))
    pred, conf, gt, mask = _dense(1, ch=3)
    assert gradcheck(lambda p, c: L.points_loss(p, c, gt, mask)["loss_points"],
                     (pred.requires_grad_(), conf.requires_grad_()))


@pytest.mark.parametrize("which", ["depth", "points"])
def test_confidence_term_is_bounded_below_as_conf_grows(which):
    pred, _, gt, mask = _dense(2, ch=1 if which == "depth" else 3)
    alpha, conf_max = 0.2, 100.0
    bound = -alpha * torch.log(torch.tensor(conf_max, dtype=torch.float64)).item()
    fn = L.depth_loss if which == "depth" else L.points_loss
    values = []
    for conf_value in (1.0, 1e2, 1e6, 1e30):
        conf = torch.full(mask.shape, conf_value, dtype=torch.float64, requires_grad=True)
        for p in (pred, gt):  # also with zero error, where upstream's loss falls to -inf
            out = fn(p, conf, gt, mask, alpha=alpha, conf_max=conf_max)[f"loss_{which}"]
            if conf_value != float("inf"):
                out.backward()
                assert torch.isfinite(conf.grad).all()
                conf.grad = None
            values.append(out.item())
    assert all(v >= bound - 1e-12 for v in values)
    assert min(values) == pytest.approx(bound)  # reached with zero error at conf >= conf_max


def test_confidence_regression_empty_mask():
    err = torch.rand(2, 3, 4, requires_grad=True)
    conf = torch.ones(2, 3, 4, requires_grad=True)
    out = L.confidence_regression(err, conf, torch.zeros(2, 3, 4))
    out.backward()
    assert out.item() == 0.0 and torch.isfinite(err.grad).all() and torch.isfinite(conf.grad).all()


def test_psnr():
    x = torch.zeros(1, 3, 4, 4)
    assert L.psnr(x, x + 0.1).item() == pytest.approx(20.0, abs=1e-4)
