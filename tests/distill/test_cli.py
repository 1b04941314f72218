"""The CLI front door: help, and bad input as one line on stderr with exit code 2 (no traceback)."""
import subprocess
import sys

from distill.cli import main


def _run(*args):
    return subprocess.run([sys.executable, "-m", "distill.cli", *args], capture_output=True, text=True, timeout=120)


def test_help_lists_commands():
    r = _run("--help")
    assert r.returncode == 0
    for cmd in ("demo", "render-dataset", "bench", "eval-geometry"):
        assert cmd in r.stdout


def test_bad_input_is_one_line_exit_2(tmp_path):
    r = _run("render-dataset", "--scenes", "0", "--out", str(tmp_path / "x"))
    assert r.returncode == 2
    assert "Traceback" not in r.stderr and len(r.stderr.strip().splitlines()) == 1
    assert "--scenes" in r.stderr


def test_existing_output_refused(tmp_path, capsys):
    (tmp_path / "demo").mkdir()
    assert main(["demo", "--out", str(tmp_path / "demo")]) == 2
    err = capsys.readouterr().err
    assert "--overwrite" in err and "Traceback" not in err


# ----------------------------------------------------------------------------- one vocabulary (issue 26 §3)
# Each of these fails on the main before issue 26: no --version, no defaults in --help, --resolution / --sizes /
# --size H W, --geometry predicted vs model, --intrinsics true, --mesh fused vs poisson, no progress in a log.

import argparse  # noqa: E402
import time  # noqa: E402

import pytest  # noqa: E402

from distill.cli import build_parser  # noqa: E402
from distill.commands.options import parse_sizes  # noqa: E402


def _subparsers(parser, name="distill"):
    yield name, parser
    for a in parser._actions:
        if isinstance(a, argparse._SubParsersAction):
            for n, sp in a.choices.items():
                yield from _subparsers(sp, f"{name} {n}")


def _options(parser):
    return {s: a for a in parser._actions for s in a.option_strings}


def test_version(capsys):
    import distill
    with pytest.raises(SystemExit) as e:
        build_parser().parse_args(["--version"])
    assert e.value.code == 0 and capsys.readouterr().out.strip() == f"distill {distill.__version__}"


def test_help_shows_every_default():
    """Every option that takes a value says its default in --help (a None default in words: `default: all`)."""
    missing = []
    for name, p in _subparsers(build_parser()):
        fmt = p._get_formatter()
        for a in p._actions:
            if (not a.option_strings or a.help == argparse.SUPPRESS or a.nargs == 0 or a.required
                    or isinstance(a, (argparse._HelpAction, argparse._VersionAction))):
                continue
            if name.startswith("distill bench") and a.default is None:
                continue  # bench: None is "the preset's" / "not run", said in the bench's description
            if "default" not in fmt._get_help_string(a).lower():
                missing.append(f"{name} {a.option_strings[0]}")
    assert not missing, missing
    text = build_parser()._subparsers._group_actions[0].choices["reconstruct"].format_help()
    assert "(default: 32)" in text and "(default: 518)" in text and "(default: 30,000)" in text


def test_one_size_word_and_syntax():
    """--size N or HxW everywhere; no --resolution or --sizes in any help; lists space-separated."""
    for name, p in _subparsers(build_parser()):
        text = p.format_help()
        assert "--resolution" not in text and "--sizes" not in text, name
    assert parse_sizes(["126", "126"]) == [(126, 126)]                     # the old --size H W, kept
    assert parse_sizes(["126x126", "112x168", "168x112"]) == [(126, 126), (112, 168), (168, 112)]
    assert parse_sizes(["56"]) == [(56, 56)] and parse_sizes(["112x168"]) == [(112, 168)]


@pytest.mark.parametrize("argv, sizes", [
    ("render-dataset --rig varied --ground-texture noise --azimuth-span 30 --scenes 16 --views 8 --sizes 126x126 "
     "112x168 168x112 --out data/eval_noise_arc30 --seed 5100 --renderer gl", [(126, 126), (112, 168), (168, 112)]),
    ("render-dataset --scenes 4 --views 8 --size 126 126 --out data/eval --seed 1000", [(126, 126)]),
])
def test_issue24_commands_parse_as_written(argv, sizes, capsys):
    args = build_parser().parse_args(argv.split())
    assert parse_sizes(args.size) == sizes
    err = capsys.readouterr().err
    assert err.count("\n") <= 2 and ("deprecated" in err or not err)


def test_geometry_and_camera_words_and_aliases(capsys):
    sub = build_parser()._subparsers._group_actions[0].choices
    assert set(_options(sub["eval"])["--geometry"].choices) == {"model", "depth", "cameras", "oracle"}
    assert {"model", "oracle"} <= set(_options(sub["demo"])["--geometry"].choices)
    assert set(_options(sub["eval-geometry"])["--intrinsics"].choices) == {"model", "oracle"}
    for cmd in ("eval", "eval-geometry"):
        assert set(_options(sub[cmd])["--cameras"].choices) == {"solved", "head"}
    a = build_parser().parse_args(["eval", "--data", "d", "--geometry", "predicted"])
    assert a.geometry == "model" and "use --geometry model" in capsys.readouterr().err
    a = build_parser().parse_args(["eval-geometry", "--data", "d", "--intrinsics", "true"])
    assert a.intrinsics == "oracle"


def test_same_mesh_choices():
    sub = build_parser()._subparsers._group_actions[0].choices
    seen = {c: (tuple(_options(sub[c])["--mesh"].choices), "--poisson-depth" in _options(sub[c]),
                "--faces" in _options(sub[c]), "--texture" in _options(sub[c]))
            for c in ("demo", "reconstruct", "export")}
    assert len(set(seen.values())) == 1 and seen["export"][0] == ("poisson", "tsdf", "views"), seen
    a = build_parser().parse_args(["reconstruct", "x", "--weights", "w", "--out", "o", "--mesh", "fused"])
    assert a.mesh == "poisson"


def test_demo_geometry_auto_help_says_one_thing():
    """The old help said auto is `depth ... then model` while the description said the oracle is never the
    default although auto picks the oracle without weights."""
    sub = build_parser()._subparsers._group_actions[0].choices
    text = " ".join(sub["demo"].format_help().split())
    assert "never the default" not in text
    assert "oracle when no weights are shipped" in text


def test_progress_lines_in_a_log(capsys):
    """A stage longer than heartbeat_s prints `still running` lines (with the stages, on stdout: stderr keeps the
    one-line error) when the output is not a terminal (pytest's capture is not one)."""
    from distill.pipeline import Progress

    p = Progress(1, "t")
    p.heartbeat_s = 0.05
    with p.stage("slow step"):
        time.sleep(0.3)
    got = capsys.readouterr()
    assert got.out.count("still running") >= 2 and "t [1/1] slow step ... still running" in got.out
    assert not got.err
