"""Analytic scenes: primitives, the exact emission-absorption solver, TOML scene files."""

from nerfvol.scenes.loader import SceneError, load_scene, parse_scene, scene_files
from nerfvol.scenes.primitives import Box, Ellipsoid, GaussianBlob, Shell, Sphere, euler_xyz
from nerfvol.scenes.scene import GroundTruthKind, Requirements, Rig, Scene
from nerfvol.scenes.solver import GroundTruth, solve

__all__ = [
    "Box",
    "Ellipsoid",
    "GaussianBlob",
    "GroundTruth",
    "GroundTruthKind",
    "Requirements",
    "Rig",
    "Scene",
    "SceneError",
    "Shell",
    "Sphere",
    "euler_xyz",
    "load_scene",
    "parse_scene",
    "scene_files",
    "solve",
]
