"""--intrinsics given alone: a focal length, a K file or the photos' EXIF, carried through the preprocessing."""
import numpy as np
import pytest
import torch
from PIL import Image

from distill.intrinsics import IntrinsicsError, exif_focal_px, frames_intrinsics, parse_spec, read_k_file


def _photo(path, w=400, h=300, exif=None):
    img = Image.fromarray(np.zeros((h, w, 3), np.uint8))
    if exif is None:
        img.save(path)
        return path
    ex = Image.Exif()
    sub = ex.get_ifd(0x8769)
    sub.update(exif)
    img.save(path, exif=ex)
    return path


def test_exif_focal_from_the_sensor_and_from_the_35mm_equivalent(tmp_path):
    # 4.0 mm over a sensor of 100 px per mm (2540 per inch): 400 px
    p = _photo(tmp_path / "a.jpg", exif={37386: 4.0, 41486: 2540.0, 41488: 2})
    assert exif_focal_px(p) == pytest.approx(400.0)
    # 27 mm equivalent on a 400 px wide photo: 27 / 36 * 400 = 300 px
    p = _photo(tmp_path / "b.jpg", exif={41989: 27})
    assert exif_focal_px(p) == pytest.approx(300.0)
    with pytest.raises(IntrinsicsError, match="c.png: no EXIF focal length"):
        exif_focal_px(_photo(tmp_path / "c.png"))


def test_spec_words_numbers_and_files(tmp_path):
    assert parse_spec(None) is None and parse_spec("model") is None
    assert parse_spec("exif") == "exif" and parse_spec("true") == "true"
    assert parse_spec("512.5") == 512.5
    with pytest.raises(IntrinsicsError, match="positive number"):
        parse_spec("-3")
    with pytest.raises(IntrinsicsError, match="neither"):
        parse_spec(str(tmp_path / "missing.txt"))
    f = tmp_path / "K.txt"
    np.savetxt(f, np.array([[500, 0, 200], [0, 500, 150], [0, 0, 1.0]]))
    assert parse_spec(str(f)) == f
    assert read_k_file(f, 3).shape == (3, 3, 3)
    np.savetxt(f, np.array([[500, 0, 200], [0, 0, 150], [0, 0, 1.0]]))
    with pytest.raises(IntrinsicsError, match="not an intrinsic matrix"):
        read_k_file(f, 1)


def test_a_focal_length_follows_the_resize_to_the_models_frames():
    # a 1036 x 777 photo: crop mode resizes to width 518 (factor 0.5), height round(777 * 0.5 / 14) * 14 = 392
    K = frames_intrinsics(800.0, [None], [(777, 1036)], "crop", (392, 518), (392, 518))
    assert K[0, 0, 0] == pytest.approx(400.0, rel=1e-3)
    # then down to width 252: half again (a few 0.1 % for the height's rounding to 14)
    K2 = frames_intrinsics(800.0, [None], [(777, 1036)], "crop", (392, 518), (196, 252))
    assert K2[0, 0, 0] == pytest.approx(400.0 * 252 / 518, rel=1e-3)
    with pytest.raises(IntrinsicsError, match="video frames carry no EXIF"):
        frames_intrinsics("exif", [None], [(777, 1036)], "crop", (392, 518), (392, 518))
