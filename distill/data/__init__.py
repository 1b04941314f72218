"""Procedural scenes, rendered datasets, and a reader for nerfstudio / Blender `transforms.json` datasets."""
from .dataset import Dataset, load_dataset, write_scene_dataset
from .scenes import ProceduralScene, make_scene
from .textures import checker, noise, stripes

__all__ = ["ProceduralScene", "make_scene", "Dataset", "load_dataset", "write_scene_dataset",
           "checker", "noise", "stripes"]
