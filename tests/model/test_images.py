"""Preprocessing equals the release's load_and_preprocess_images (PIL + ToTensor) for crop and pad modes."""
import numpy as np
import pytest
import torch
from PIL import Image

from model import preprocess_images, resize_bicubic_uint8, to_rgb_uint8


def release_preprocess(pil_images, mode):
    """The release's loader (vggt/utils/load_fn.py) restated on already-opened PIL images, ToTensor as /255."""
    out, shapes = [], set()
    for img in pil_images:
        if img.mode == "RGBA":
            img = Image.alpha_composite(Image.new("RGBA", img.size, (255, 255, 255, 255)), img)
        img = img.convert("RGB")
        width, height = img.size
        if mode == "pad" and width < height:
            new_h, new_w = 518, round(width * (518 / height) / 14) * 14
        else:
            new_w, new_h = 518, round(height * (518 / width) / 14) * 14
        img = img.resize((new_w, new_h), Image.Resampling.BICUBIC)
        t = torch.from_numpy(np.asarray(img).copy()).permute(2, 0, 1).float().div(255)
        if mode == "crop" and new_h > 518:
            top = (new_h - 518) // 2
            t = t[:, top:top + 518]
        if mode == "pad":
            hp, wp = 518 - t.shape[1], 518 - t.shape[2]
            if hp > 0 or wp > 0:
                t = torch.nn.functional.pad(t, (wp // 2, wp - wp // 2, hp // 2, hp - hp // 2), value=1.0)
        shapes.add(tuple(t.shape[1:]))
        out.append(t)
    mh, mw = max(s[0] for s in shapes), max(s[1] for s in shapes)
    padded = []
    for t in out:
        hp, wp = mh - t.shape[1], mw - t.shape[2]
        padded.append(torch.nn.functional.pad(t, (wp // 2, wp - wp // 2, hp // 2, hp - hp // 2), value=1.0))
    return torch.stack(padded)


def random_image(h, w, mode, seed):
    g = np.random.default_rng(seed)
    channels = {"L": 1, "LA": 2, "RGB": 3, "RGBA": 4}[mode]
    a = g.integers(0, 256, (h, w, channels), dtype=np.uint8)
    if mode == "RGBA":
        a[: h // 3, :, 3] = 0  # fully transparent band
    return Image.fromarray(a[..., 0] if channels == 1 else a, mode)


@pytest.mark.parametrize("mode", ["crop", "pad"])
@pytest.mark.parametrize("size", [(333, 517), (480, 640), (701, 379), (1, 5), (97, 97), (300, 1000)])
def test_matches_release_for_odd_sizes(mode, size):
    img = random_image(*size, "RGB", seed=size[0])
    ref = release_preprocess([img], mode)
    got = preprocess_images([img], mode)
    assert got.shape == ref.shape and got.dtype == torch.float32
    assert torch.equal(got, ref)


@pytest.mark.parametrize("pil_mode", ["RGBA", "L", "LA"])
@pytest.mark.parametrize("mode", ["crop", "pad"])
def test_rgba_and_greyscale(pil_mode, mode):
    img = random_image(91, 143, pil_mode, seed=3)
    ref = release_preprocess([img], mode)
    assert torch.equal(preprocess_images([img], mode), ref)
    # the same pixels as a tensor [H, W, C] give the same result
    arr = torch.from_numpy(np.asarray(img).copy())
    assert torch.equal(preprocess_images([arr], mode), ref)


def test_rgba_composites_on_white_exactly():
    a = np.random.default_rng(0).integers(0, 256, (40, 50, 4), dtype=np.uint8)
    img = Image.fromarray(a, "RGBA")
    ref = np.asarray(Image.alpha_composite(Image.new("RGBA", img.size, (255,) * 4), img).convert("RGB"))
    assert np.array_equal(to_rgb_uint8(torch.from_numpy(a)).numpy(), ref)


def test_mixed_sizes_are_padded_white_to_the_largest():
    imgs = [random_image(350, 518, "RGB", 1), random_image(700, 350, "RGB", 2), random_image(100, 300, "RGBA", 3)]
    for mode in ("crop", "pad"):
        ref = release_preprocess(imgs, mode)
        got = preprocess_images(imgs, mode)
        assert torch.equal(got, ref)
    assert preprocess_images(imgs, "crop").shape == (3, 3, 518, 518)


@pytest.mark.parametrize("src,dst", [((1080, 1920), (294, 518)), ((300, 400), (392, 518)), ((77, 101), (392, 518)),
                                     ((600, 600), (518, 518)), ((40, 40), (21, 21))])
def test_resize_is_pil_bicubic_bit_for_bit(src, dst):
    a = np.random.default_rng(1).integers(0, 256, (*src, 3), dtype=np.uint8)
    ref = np.asarray(Image.fromarray(a).resize(dst[::-1], Image.Resampling.BICUBIC))
    assert np.array_equal(resize_bicubic_uint8(torch.from_numpy(a), *dst).numpy(), ref)


def test_float_images_and_errors():
    x = torch.rand(60, 80, 3)
    assert preprocess_images([x]).shape == (1, 3, 392, 518)
    with pytest.raises(ValueError, match="at least one"):
        preprocess_images([])
    with pytest.raises(ValueError, match="mode"):
        preprocess_images([x], mode="squash")
    with pytest.raises(ValueError, match="channels last"):
        preprocess_images([torch.rand(3, 60, 80, 2)])
    with pytest.raises(ValueError, match="uint8"):
        preprocess_images([torch.zeros(10, 10, 3, dtype=torch.int32)])
    with pytest.raises(ValueError, match="elongated"):
        preprocess_images([torch.rand(1, 2000, 3)])
