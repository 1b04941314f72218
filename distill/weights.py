"""Where the shipped weights live (package data), and how to find them."""
from __future__ import annotations

from pathlib import Path

ASSETS = Path(__file__).parent / "assets" / "weights"
TINY_NVS = ASSETS / "tiny_nvs"  # config.json + model.safetensors


def shipped_weights() -> Path | None:
    """The tiny VGGTNVS weights trained by `distill train configs/tiny_nvs.yaml` (ASSETS/README.md), if shipped."""
    return TINY_NVS if (TINY_NVS / "model.safetensors").exists() else None
