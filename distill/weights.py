"""Where the shipped weights live (package data, distill/assets/weights/), and how to find them."""
from __future__ import annotations

from pathlib import Path

ASSETS = Path(__file__).parent / "assets" / "weights"
WEIGHT_NAMES = ("model.safetensors", "model.pt")


def shipped_weights(assets: Path = ASSETS) -> tuple[Path, str | None] | None:
    """(weights, config) shipped under distill/assets/weights/: a folder with config.json and model.safetensors /
    model.pt (what `distill train` writes as runs/NAME/model), config None; or a bare tiny*.safetensors file,
    config "tiny".
    Names with "nvs" first (the generative head); None when nothing is shipped."""
    if not assets.is_dir():
        return None
    found: list[tuple[Path, str | None]] = [
        (d, None) for d in sorted(assets.iterdir())
        if d.is_dir() and (d / "config.json").is_file() and any((d / n).is_file() for n in WEIGHT_NAMES)]
    found += [(f, "tiny") for f in sorted(assets.glob("tiny*.safetensors"))]
    found.sort(key=lambda wc: "nvs" not in wc[0].name)
    return found[0] if found else None
