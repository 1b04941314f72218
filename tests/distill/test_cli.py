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
