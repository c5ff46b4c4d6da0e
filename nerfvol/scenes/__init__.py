"""Analytic scenes: primitives, the exact emission-absorption solver, TOML scene files."""

from nerfvol.scenes.loader import SceneError, load_scene, parse_scene, scene_files
from nerfvol.scenes.primitives import Box, Ellipsoid, GaussianBlob, Shell, Sphere, euler_xyz
from nerfvol.scenes.scene import (
    ExactField,
    GroundTruthKind,
    Requirements,
    Rig,
    Scene,
    exact_field,
    packed_breakpoints,
    packed_field,
)
from nerfvol.scenes.solver import GroundTruth, solve

__all__ = [
    "Box",
    "Ellipsoid",
    "ExactField",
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
    "exact_field",
    "load_scene",
    "packed_breakpoints",
    "packed_field",
    "parse_scene",
    "scene_files",
    "solve",
]
