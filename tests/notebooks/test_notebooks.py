"""notebooks/*.py (jupytext percent format) converted and executed headless with nbclient on tiny inputs."""
import json
import os
import sys
from pathlib import Path

import pytest

jupytext = pytest.importorskip("jupytext")
nbclient = pytest.importorskip("nbclient")
pytest.importorskip("ipykernel")

ROOT = Path(__file__).resolve().parents[2]
NOTEBOOKS = ROOT / "notebooks"
KERNEL = "vggt-distill-tests"
# a sweep of a few seconds: one scene at 24 px, two spp, no planner, one face budget, one model config, two k
TINY_SWEEP = ("--scenes occluders --sizes 24 --spp 4 32 --depths 3 --supersample 1 --ref-spp 128 --no-plan "
              "--faces 300 --textures 32 64 --bake-size 32 --bake-views 4 --models tiny --model-size 28 "
              "--model-frames 2 --speedup-layers 0 4 --speedup-frames 2 --speedup-size 28 --repeats 1")


@pytest.fixture(scope="module")
def kernel_dir(tmp_path_factory) -> Path:
    """A kernelspec for this interpreter (the venv's python) in a temporary folder: works in a fresh .venv
    whatever kernels Jupyter finds elsewhere."""
    d = tmp_path_factory.mktemp("kernels")
    (d / KERNEL).mkdir()
    (d / KERNEL / "kernel.json").write_text(json.dumps({
        "argv": [sys.executable, "-m", "ipykernel_launcher", "-f", "{connection_file}"],
        "display_name": "vggt-distill tests", "language": "python"}))
    return d


def _execute(name: str, kernel_dir: Path, env: dict, timeout: int = 240):
    """Execute notebooks/<name>; returns the executed notebook (nbclient raises on a failing cell)."""
    from jupyter_client.kernelspec import KernelSpecManager
    from jupyter_client.manager import KernelManager

    nb = jupytext.read(NOTEBOOKS / name)
    km = KernelManager(kernel_name=KERNEL, kernel_spec_manager=KernelSpecManager(kernel_dirs=[str(kernel_dir)]))
    client = nbclient.NotebookClient(nb, km=km, kernel_name=KERNEL, timeout=timeout, allow_errors=False,
                                     resources={"metadata": {"path": str(ROOT)}})
    full_env = {k: v for k, v in os.environ.items() if k != "MPLBACKEND"}
    full_env.update(env, MPLBACKEND="module://matplotlib_inline.backend_inline", OMP_NUM_THREADS="1")
    client.execute(env=full_env)
    return nb


def _outputs(nb, kind: str) -> list:
    out = []
    for cell in nb.cells:
        for o in cell.get("outputs", []):
            if kind == "image" and "image/png" in o.get("data", {}):
                out.append(o)
            elif kind == "text" and o.get("output_type") == "stream":
                out.append(o["text"])
            elif kind == "error" and o.get("output_type") == "error":
                out.append(o)
    return out


def test_every_notebook_is_a_paired_percent_script():
    names = sorted(p.name for p in NOTEBOOKS.glob("*.py"))
    assert names == ["accuracy_vs_time.py", "consistency_analysis.py", "training_curves.py"]
    for n in names:
        text = (NOTEBOOKS / n).read_text()
        assert "formats: ipynb,py:percent" in text and "# %%" in text, n
    assert not list(NOTEBOOKS.glob("*.ipynb")) or (NOTEBOOKS / ".gitignore").read_text().count("*.ipynb")


def test_accuracy_vs_time_runs_its_own_sweep(kernel_dir, tmp_path):
    sweep = tmp_path / "sweep"
    nb = _execute("accuracy_vs_time.py", kernel_dir, {"TRADEOFF_ARGS": TINY_SWEEP, "TRADEOFF_OUT": str(sweep),
                                                      "NOTEBOOK_OUT": str(tmp_path / "fig")})
    assert not _outputs(nb, "error")
    for f in ("tradeoff.csv", "tradeoff.png", "tradeoff.md"):
        assert (sweep / f).stat().st_size > 0, f
    for f in ("pareto.png", "psnr_vs_spp.png", "bake_budget.png"):
        assert (tmp_path / "fig" / f).stat().st_size > 1000, f
    assert len(_outputs(nb, "image")) >= 3
    text = "".join(_outputs(nb, "text"))
    assert "rows from" in text and "| occluders | 24 |" in text  # the fastest-setting table
    md = (sweep / "tradeoff.md").read_text()
    assert "path d=3 spp=32" in md and "faces=" in md and "tiny S=2+1" in md


def test_consistency_analysis_splits_visible_and_disoccluded(kernel_dir, tmp_path):
    nb = _execute("consistency_analysis.py", kernel_dir, {"CONSISTENCY_STEPS": "2", "CONSISTENCY_SIZE": "42",
                                                          "NOTEBOOK_OUT": str(tmp_path)})
    assert not _outputs(nb, "error")
    for f in ("views.png", "errors.png"):
        assert (tmp_path / f).stat().st_size > 1000, f
    assert len(_outputs(nb, "image")) >= 2
    text = "".join(_outputs(nb, "text"))
    for region in ("visible", "edge", "disoccluded", "background"):
        assert region in text
    assert "teacher against truth" in text


def test_training_curves_from_a_tiny_run(kernel_dir, tmp_path):
    nb = _execute("training_curves.py", kernel_dir, {"TRAINING_STEPS": "3", "NOTEBOOK_OUT": str(tmp_path)})
    assert not _outputs(nb, "error")
    assert (tmp_path / "curves.png").stat().st_size > 1000
    assert len(_outputs(nb, "image")) >= 1
    text = "".join(_outputs(nb, "text"))
    assert "3 records, last step 3" in text and "s/step" in text


def test_training_curves_reads_a_given_log(kernel_dir, tmp_path):
    run = tmp_path / "run"
    run.mkdir()
    lines = [json.dumps({"step": s, "loss": 1.0 / s, "loss_photometric": 0.9 / s, "psnr": 10.0 + s, "lr": 1e-3,
                         "grad_norm": 0.5, "seconds": 0.1}) for s in range(1, 6)]
    (run / "metrics.jsonl").write_text("\n".join(lines) + "\n{\"step\": 6, \"lo")  # a torn last line
    nb = _execute("training_curves.py", kernel_dir, {"TRAINING_LOG": str(run), "NOTEBOOK_OUT": str(tmp_path / "f")})
    text = "".join(_outputs(nb, "text"))
    assert "run: 5 records, last step 5" in text
    assert (tmp_path / "f" / "curves.png").exists()
