"""The tradeoff CSV the accuracy notebook reads: Pareto marking, round trip, atomic outputs, input errors."""
import argparse
import math

import pytest

from distill.bench import tradeoff
from distill.errors import DistillError


def _rows():
    mk = tradeoff._row
    return [mk(axis="render", scene="s", setting="a", renderer="gl", integrator="raster", supersample=1, spp=1,
               max_depth=0, size=8, time_s=0.01, psnr=20.0, ssim=0.8),
            mk(axis="render", scene="s", setting="b", renderer="mitsuba", integrator="path", supersample=1, spp=4,
               max_depth=3, size=8, time_s=0.02, psnr=19.0, ssim=0.9),   # slower and worse PSNR: off that front
            mk(axis="render", scene="s", setting="c", renderer="mitsuba", integrator="path", supersample=1, spp=64,
               max_depth=3, size=8, time_s=0.30, psnr=35.0, ssim=0.99),
            mk(axis="model", scene="random", setting="tiny S=2+1", renderer="model", model="tiny", size=28,
               time_s=0.1, note="time only")]


def test_pareto_front():
    assert tradeoff.pareto_mask([1, 2, 3, 4], [10, 9, 12, 12]) == [True, False, True, False]
    assert tradeoff.pareto_mask([1, 1], [5, 5]) == [True, True]  # ties dominate nothing
    assert tradeoff.pareto_mask([1, 2], [math.nan, 3]) == [False, True]
    rows = _rows()
    tradeoff.mark_pareto(rows)
    assert [r["pareto_psnr"] for r in rows] == [True, False, True, False]
    assert [r["pareto_ssim"] for r in rows] == [True, True, True, False]


def test_outputs_round_trip_and_refuse_to_overwrite(tmp_path):
    rows = _rows()
    tradeoff.mark_pareto(rows)
    st = tradeoff.PRESETS["quick"]
    paths = tradeoff.write_outputs(rows, [], st, tmp_path)
    back = tradeoff.read_csv(paths["csv"])
    assert [r["setting"] for r in back] == [r["setting"] for r in rows]
    assert back[2]["spp"] == 64 and back[2]["psnr"] == pytest.approx(35.0) and back[0]["pareto_psnr"] is True
    assert math.isnan(back[3]["psnr"]) and back[3]["faces"] == ""
    assert paths["png"].read_bytes()[:4] == b"\x89PNG"
    md = paths["md"].read_text()
    assert "**a**" in md and "**b**" not in md and "| b |" in md and "distill bench tradeoff --scenes occluders" in md
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]  # no temporary files left behind
    assert all(p.stat().st_mode & 0o044 for p in paths.values())  # readable by others, as a plain open() makes it
    with pytest.raises(DistillError, match="--overwrite"):
        tradeoff.write_outputs(rows, [], st, tmp_path)
    tradeoff.write_outputs(rows, [], st, tmp_path, overwrite=True)


def test_bad_inputs_name_the_option_and_the_fix(tmp_path):
    p = argparse.ArgumentParser()
    tradeoff.add_arguments(p)
    for argv, match in ((["--scenes", "nope"], "--scenes.*choose from"), (["--spp", "0"], "--spp.*>= 1"),
                        (["--depths", "2"], "--depths.*>= 3"), (["--supersample", "4"], "odd"),
                        (["--models", "huge"], "--models.*choose from"),
                        (["--model-size", "50"], "multiple of its patch size 14")):
        with pytest.raises(DistillError, match=match):
            tradeoff.settings_from_args(p.parse_args(["--quick", *argv]))
    st = tradeoff.settings_from_args(p.parse_args(["--quick", "--no-bake", "--sizes", "16"]))
    assert st.faces == () and st.sizes == (16,) and st.spp == tradeoff.PRESETS["quick"].spp
    assert "--no-bake" in tradeoff.command_for(st)
    with pytest.raises(DistillError, match="no such tradeoff CSV"):
        tradeoff.read_csv(tmp_path / "missing.csv")
    (tmp_path / "x.csv").write_text("a,b\n1,2\n")
    with pytest.raises(DistillError, match="missing columns"):
        tradeoff.read_csv(tmp_path / "x.csv")


def _overlaps(labels, renderer):
    boxes = [t.get_window_extent(renderer) for t in labels if t.get_visible() and t.get_text()]
    return [(a, b) for i, a in enumerate(boxes) for b in boxes[i + 1:] if a.overlaps(b)]


def test_log_time_axes_label_without_overlap():
    """A bake sweep within one decade of time (0.6-3 s, as the sphere's is) on a log axis: its tick labels
    (major and minor) do not overlap, and there are at least two of them to read a value by."""
    mk = tradeoff._row
    rows = [mk(axis="bake", scene="sphere", setting=f"f{f} t{t}", faces=f, texture=t, size=64,
               time_s=0.6 * (1.35 ** k), psnr=20.0 + k, ssim=0.8 + 0.01 * k)
            for k, (f, t) in enumerate((f, t) for f in (500, 2000, 8000) for t in (128, 256, 512))]
    # and a render scene over five decades (GL at a millisecond to Mitsuba at tens of seconds)
    rows += [mk(axis="render", scene="s", setting=f"r{k}", renderer="mitsuba", integrator="path", supersample=1,
                spp=2 ** k, max_depth=3, size=64, time_s=0.0011 * 3.1 ** k, psnr=20.0 + k, ssim=0.8 + 0.01 * k)
             for k in range(10)]
    tradeoff.mark_pareto(rows)
    fig = tradeoff.plot(rows)
    try:
        fig.canvas.draw()
        renderer = fig.canvas.get_renderer()
        for ax in fig.axes:
            labels = ax.get_xticklabels(minor=False) + ax.get_xticklabels(minor=True)
            lo, hi = ax.get_xlim()
            shown = [t for t in labels if t.get_visible() and t.get_text() and lo <= t.get_position()[0] <= hi]
            assert not _overlaps(shown, renderer), [t.get_text() for t in shown]
            assert len(shown) >= 2, [t.get_text() for t in shown]
    finally:
        import matplotlib.pyplot as plt
        plt.close(fig)
