"""Scenes read from disk when drawn, for sets larger than memory (data.loader=stream): a sharded layout, an epoch
order seeded per epoch, split over training processes and DataLoader workers.

Layout (README, "The 1B recipe"): `data.path` holds shards named `shard_*`, taken in sorted name order, each
either a folder of scene folders (`shard_0000/<scene>/transforms.json`) or a text file (`shard_0001.txt`) listing
scene folders one per line (relative to data.path, or absolute; blank lines and `#` comments skipped), so an
existing set is sharded without moving it. Without shards, data.path is read as loader=memory reads it.

Order: the scenes form one global stream, epoch after epoch, each epoch a seeded permutation of all scenes.
Position j is scene order(epoch j // N)[j % N], with its views drawn from a generator seeded by (seed, j), so a
sample depends on its position only. Step s's global batch is positions [s*B, (s+1)*B); process r of W takes the
positions = r (mod W) of it, worker w of K the r-th process's every K-th (DataLoader interleaves its workers in
order), so the numbers do not depend on W or K, and within an epoch every scene is read exactly once over all
processes and workers. The state is one position (step * B), so resumes are exact.
"""
from __future__ import annotations

import functools
import itertools
import random
from pathlib import Path
from typing import Iterator

import numpy as np
import torch
from torch.utils.data import DataLoader, IterableDataset, get_worker_info

from ..errors import DistillError
from .sampling import Scene, _scene_dirs, load_scene

SHARD_PREFIX = "shard_"


def _mix(*values: int) -> int:
    """One 63-bit seed from several integers (numpy's SeedSequence: nearby inputs give unrelated seeds)."""
    return int(np.random.SeedSequence([int(v) for v in values]).generate_state(1, np.uint64)[0] >> np.uint64(1))


def list_scenes(path: str | Path, max_scenes: int = 0) -> list[Path]:
    """The scene folders of a set in their fixed order: the shards' scenes (see the module docstring) or, with no
    `shard_*` entry, the scene folder or folder of scene folders itself. The first `max_scenes` when > 0."""
    root = Path(path)
    if max_scenes < 0:
        raise DistillError(f"max_scenes={max_scenes}: use 0 (every scene) or a positive count")
    shards = sorted(p for p in root.iterdir() if p.name.startswith(SHARD_PREFIX)) if root.is_dir() else []
    if not shards:
        return _scene_dirs(root, max_scenes)
    scenes, seen = [], {}
    for shard in shards:
        if shard.is_dir():
            found = _scene_dirs(shard, 0)  # its scene folders (or the shard itself, if it is one scene)
            where = [f"{shard}"] * len(found)
        elif shard.suffix == ".txt":
            found, where = [], []
            for number, line in enumerate(shard.read_text().splitlines(), 1):
                line = line.split("#", 1)[0].strip()
                if not line:
                    continue
                scene = Path(line) if Path(line).is_absolute() else root / line
                if not (scene / "transforms.json").is_file():
                    raise DistillError(f"{shard}:{number}: {line!r} is not a scene folder (no transforms.json); fix "
                                       "the line (paths are relative to data.path) or remove it")
                found.append(scene)
                where.append(f"{shard}:{number}")
        else:
            raise DistillError(f"{shard}: a shard is a folder of scene folders or a .txt list of them; rename or "
                               "move this entry out of data.path")
        for scene, at in zip(found, where):
            key = scene.resolve()
            if key in seen:
                raise DistillError(f"{at}: scene {scene} is already listed at {seen[key]}; list each scene once "
                                   "(every scene is read once per epoch)")
            seen[key] = at
            scenes.append(scene)
    if not scenes:
        raise DistillError(f"data.path={root}: its shards ({shards[0].name}, ...) list no scene folders")
    return scenes[:max_scenes] if max_scenes else scenes


def epoch_order(n: int, seed: int, epoch: int) -> list[int]:
    """The scenes' order in `epoch`: a permutation of range(n) seeded by (seed, epoch)."""
    return torch.randperm(n, generator=torch.Generator().manual_seed(_mix(seed, epoch))).tolist()


def _seed_worker(seed: int, rank: int, worker: int) -> None:
    """Global RNGs of a DataLoader worker seeded by (seed, rank, worker): a library's draws repeat run to run."""
    s = _mix(seed, rank, worker)
    torch.manual_seed(s)
    np.random.seed(s % 2**32)
    random.seed(s)


class SceneStream(IterableDataset):
    """The samples' scenes of process `rank` of `world`, from global position `position` on (see the module
    docstring). Yields (position, Scene of the drawn `views` views, in draw order)."""

    def __init__(self, scenes: list[Path], views: int, seed: int, patch_size: int, allow_outside: bool = False,
                 rank: int = 0, world: int = 1) -> None:
        if not scenes:
            raise DistillError("data: no scenes to stream")
        self.scenes, self.views, self.seed, self.patch_size = list(scenes), views, seed, patch_size
        self.allow_outside, self.rank, self.world = allow_outside, rank, world
        self.position = 0  # the global position of the next batch's first sample

    def scene_at(self, position: int) -> int:
        """Index into `scenes` of global position `position`."""
        n = len(self.scenes)
        return epoch_order(n, self.seed, position // n)[position % n]

    def positions(self, worker: int = 0, workers: int = 1) -> Iterator[int]:
        """Global positions this process's worker `worker` of `workers` reads from `position` on, in order
        (endless; `position` is read now, once: the training loop advances it as it consumes)."""
        start = self.position + self.rank
        return (start + self.world * k for k in itertools.count(worker, workers))

    def item(self, position: int) -> tuple[int, Scene]:
        folder = self.scenes[self.scene_at(position)]
        scene = load_scene(folder, self.patch_size, self.allow_outside)
        n = len(scene.images)
        if n < self.views:
            raise DistillError(f"{folder}: {n} views but each sample needs {self.views} (source_views + "
                               "target_views); remove the scene from its shard or ask for fewer views")
        g = torch.Generator().manual_seed(_mix(self.seed, position))
        idx = torch.randperm(n, generator=g)[:self.views]
        depth = None if scene.depth is None else scene.depth[idx]
        return position, Scene(scene.name, scene.images[idx], scene.K[idx], scene.cam_from_world[idx], depth)

    def _item_or_error(self, position: int) -> tuple[int, Scene | DistillError]:
        try:
            return self.item(position)
        except DistillError as exc:  # handed back as a value: DataLoader would wrap it in a worker traceback
            return position, exc

    def __iter__(self) -> Iterator[tuple[int, Scene | DistillError]]:
        info = get_worker_info()
        worker, workers = (info.id, info.num_workers) if info is not None else (0, 1)
        return map(self._item_or_error, self.positions(worker, workers))

    def reader(self, workers: int = 0) -> Iterator[tuple[int, Scene]]:
        """This process's items from `position` on, read in the calling process (workers=0) or by `workers`
        DataLoader processes (same items, same order; a bad scene raises its DistillError here). Its own
        generator: the global torch RNG is not drawn."""
        items = iter(self) if workers == 0 else iter(DataLoader(
            self, batch_size=None, num_workers=workers,
            worker_init_fn=functools.partial(_seed_worker, self.seed, self.rank),
            generator=torch.Generator().manual_seed(_mix(self.seed, self.rank, self.position))))
        error = None
        for position, scene in items:
            if isinstance(scene, DistillError):
                error = scene
                break
            yield position, scene
        del items  # the workers stop now, not when the error's traceback is let go
        if error is not None:
            raise error

    def state_dict(self) -> dict:
        return {"position": self.position}

    def load_state_dict(self, state: dict) -> None:
        self.position = int(state["position"])


__all__ = ["SHARD_PREFIX", "list_scenes", "epoch_order", "SceneStream"]
