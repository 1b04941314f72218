"""Procedural scenes, a user's own mesh as a scene, rendered datasets, a reader for nerfstudio / Blender
`transforms.json` datasets (their cameras: transforms_json, the one reader and writer), and training samples drawn
from them (sampling)."""
from .dataset import Dataset, load_dataset, write_scene_dataset
from .meshes import load_mesh, mesh_scene
from .sampling import ViewSampler, collate, load_scenes, make_sample
from .scenes import ProceduralScene, make_scene
from .textures import checker, noise, stripes
from .transforms_json import Transforms, read_transforms, transforms_document

__all__ = ["ProceduralScene", "make_scene", "load_mesh", "mesh_scene", "Dataset", "load_dataset", "write_scene_dataset",
           "checker", "noise", "stripes", "load_scenes", "ViewSampler", "make_sample", "collate",
           "Transforms", "read_transforms", "transforms_document"]
