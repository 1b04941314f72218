"""Reading checkpoints (.pt/.pth state dicts, .safetensors, model folders) with errors that say what is wrong."""
from __future__ import annotations

import json
import os
from pathlib import Path

import torch
from torch import Tensor

WEIGHT_FILES = ("model.safetensors", "model.pt", "pytorch_model.bin", "model.pth")
TORCH_SUFFIXES = (".pt", ".pth", ".bin", ".ckpt")


class WeightsError(ValueError):
    """A checkpoint that cannot be loaded: missing, truncated, not a checkpoint, or not this architecture."""


def new_file_mode() -> int:
    """The mode a plain `open(path, "w")` gives a new file under the current umask (0644 under 022): what a
    temporary file from mkstemp (0600) is given before it is renamed into place, as distill.fsio.file_mode."""
    mask = os.umask(0)
    os.umask(mask)
    return 0o666 & ~mask


# appended to a load's key mismatch when neither a config nor a config.json beside the weights was given
NO_CONFIG_HINT = ("; no config.json beside the weights, so the official VGGT-1B config was assumed: give the folder "
                  "that holds config.json, or the config (config= in Python, --config NAME on the command line)")


def find_weights(path: str | os.PathLike) -> tuple[Path, dict]:
    """A weights file and the config.json fields next to it (empty when there is none).

    `path` is a weights file (the config.json in its folder, where there is one, is its config) or a folder holding
    config.json and one of WEIGHT_FILES. Never downloads.
    """
    p = Path(path)
    if not p.exists():
        raise WeightsError(f"{p}: no such file or folder (give a local .pt/.pth/.safetensors file or a folder "
                           f"with config.json and {WEIGHT_FILES[0]}; nothing is downloaded)")
    folder = p if p.is_dir() else p.parent
    config: dict = {}
    config_file = folder / "config.json"
    if config_file.is_file():
        try:
            config = json.loads(config_file.read_text())
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
            raise WeightsError(f"{config_file}: not readable JSON ({exc})") from None
        if not isinstance(config, dict):
            raise WeightsError(f"{config_file}: expected a JSON object of VGGTConfig fields, "
                               f"got {type(config).__name__}")
    if not p.is_dir():
        return p, config
    for name in WEIGHT_FILES:
        if (folder / name).is_file():
            return folder / name, config
    raise WeightsError(f"{folder}: folder holds none of {', '.join(WEIGHT_FILES)}")


def _looks_like_safetensors(head: bytes) -> bool:
    return len(head) >= 9 and head[8:9] == b"{"


def read_state_dict(path: str | os.PathLike) -> dict[str, Tensor]:
    """All tensors of a checkpoint file, on the CPU, memory-mapped where the format allows.

    A dict that wraps the state dict under exactly one of "model" / "state_dict" is unwrapped.
    """
    p = Path(path)
    try:
        with open(p, "rb") as f:
            head = f.read(16)
    except OSError as exc:
        raise WeightsError(f"{p}: cannot be read ({exc.strerror or exc})") from None
    if not head:
        raise WeightsError(f"{p}: the file is empty")
    if p.suffix == ".safetensors" or (p.suffix not in TORCH_SUFFIXES and _looks_like_safetensors(head)):
        return _read_safetensors(p)
    if p.suffix not in TORCH_SUFFIXES and not (head.startswith(b"PK") or head[:1] == b"\x80"):
        raise WeightsError(f"{p}: not a checkpoint (neither a PyTorch file nor safetensors by its first bytes)")
    return _unwrap(_read_torch(p), p)


def _read_safetensors(p: Path) -> dict[str, Tensor]:
    try:
        from safetensors.torch import load_file
        return load_file(str(p), device="cpu")
    except Exception as exc:  # noqa: BLE001 - safetensors raises its own error types; all mean "bad file"
        raise WeightsError(f"{p}: not a readable safetensors file, truncated or foreign "
                           f"({type(exc).__name__}: {_first_line(exc)})") from None


def _read_torch(p: Path):
    errors = []
    for mmap in (True, False):
        try:
            return torch.load(p, map_location="cpu", weights_only=True, mmap=mmap)
        except Exception as exc:  # noqa: BLE001 - torch.load raises many types for a bad file
            errors.append(exc)
    exc = errors[-1]
    raise WeightsError(f"{p}: not a readable PyTorch checkpoint, truncated or foreign "
                       f"({type(exc).__name__}: {_first_line(exc)})") from None


def _first_line(exc: BaseException) -> str:
    text = str(exc).strip()
    return text.splitlines()[0][:200] if text else "no message"


def _unwrap(obj, p: Path) -> dict[str, Tensor]:
    if not isinstance(obj, dict):
        raise WeightsError(f"{p}: holds a {type(obj).__name__}, not a state dict")
    if obj and all(isinstance(v, Tensor) for v in obj.values()):
        return obj
    wrapped = [k for k in ("model", "state_dict") if isinstance(obj.get(k), dict)]
    if len(wrapped) == 1:
        inner = obj[wrapped[0]]
        if inner and all(isinstance(v, Tensor) for v in inner.values()):
            return inner
    if len(wrapped) > 1:
        raise WeightsError(f"{p}: ambiguous checkpoint, both 'model' and 'state_dict' hold dicts; "
                           "save the state dict alone")
    kinds = sorted({type(v).__name__ for v in obj.values()})
    raise WeightsError(f"{p}: a dict of {kinds} with keys {sorted(map(str, obj))[:5]}, not a state dict of tensors")


def compare_state_dict(state_dict: dict, expected: dict[str, torch.Size]) -> str | None:
    """None when `state_dict` has exactly the expected keys and shapes, else a one-line description."""
    if not isinstance(state_dict, dict):
        return f"expected a state dict (dict of tensors), got {type(state_dict).__name__}"
    missing = [k for k in expected if k not in state_dict]
    unexpected = [k for k in state_dict if k not in expected]
    not_tensor = [k for k in state_dict if k in expected and not isinstance(state_dict[k], Tensor)]
    misshaped = [k for k in expected if k in state_dict and k not in not_tensor
                 and tuple(state_dict[k].shape) != tuple(expected[k])]
    if not (missing or unexpected or misshaped or not_tensor):
        return None
    parts = [f"{len(missing)} missing, {len(unexpected)} unexpected, {len(misshaped)} mis-shaped "
             f"of {len(expected)} expected keys"]
    if missing:
        parts.append(f"first missing {missing[0]!r}")
    if unexpected:
        parts.append(f"first unexpected {unexpected[0]!r}")
    if misshaped:
        k = misshaped[0]
        parts.append(f"first mis-shaped {k!r} (given {list(state_dict[k].shape)}, model {list(expected[k])})")
    if not_tensor:
        parts.append(f"{not_tensor[0]!r} is a {type(state_dict[not_tensor[0]]).__name__}, not a tensor")
    return "; ".join(parts)
