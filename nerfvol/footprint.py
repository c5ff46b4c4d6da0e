"""A field sized by the data: the grid resolution that resolves one pixel of the images.

A pixel of a pinhole camera with focal length ``f`` (pixels) spans ``z / f`` world units at
depth ``z``. Over a camera rig the *footprint* is that width at the scene: the median over
the training cameras of their distance to the centre of the bounds box, divided by ``f``.
A grid whose finest cell is one footprint wide resolves what the images can show and no
more (finer cells see no pixel of their own; coarser ones blur the finest detail):

    cells  = longest side of the box / footprint
    finest = 2^round(log2(cells))                    (nearest power of two, in log)
    levels = 1 + log2(finest / coarsest)             (each level twice the previous)

Example: the default scene (64 x 64, 45 degrees, radius 3.2, box 3): footprint 0.0414,
72 cells -> finest 64, coarsest 8 -> 4 levels (what ``configs/default.toml`` measured
best); the bricks scene at 400 x 400 (40 degrees, radius 4.0, box 3): footprint 0.0073,
412 cells -> finest 512, 7 levels. ``field.grid_max_res = 0`` / ``field.grid_levels = 0``
ask for this rule (``size_field``); a positive value is used as given.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from nerfvol.field import FieldConfig


def pixel_footprint(camera, poses, box_min, box_max) -> float:
    """World width of one pixel at the scene: median over ``poses [N, 4, 4]`` (camera-to-world)
    of the camera's distance to the box centre, over the focal length ``camera.focal``."""
    centre = 0.5 * (np.asarray(box_min, np.float64) + np.asarray(box_max, np.float64))
    eyes = np.asarray(poses, np.float64)[:, :3, 3]
    if eyes.shape[0] == 0:
        raise ValueError("pixel_footprint needs at least one camera pose")
    dist = float(np.median(np.linalg.norm(eyes - centre, axis=-1)))
    return dist / float(camera.focal)


def grid_levels_for(camera, poses, box_min, box_max, min_res: int) -> tuple[int, int, dict]:
    """``(levels, finest resolution, record)`` by the module's rule; ``record`` says how
    (footprint, cells, the rule) for ``metrics.json["derived"]``."""
    fp = pixel_footprint(camera, poses, box_min, box_max)
    extent = float(np.max(np.subtract(box_max, box_min)))
    cells = extent / fp
    finest = max(int(2 ** round(math.log2(cells))), int(min_res))
    levels = 1 + max(0, round(math.log2(finest / min_res)))
    record = {
        "pixel_footprint": fp,
        "cells_per_footprint": cells,
        "grid_max_res": finest,
        "grid_levels": levels,
        "rule": "finest = 2^round(log2(box side / pixel footprint)), footprint = median "
        "camera distance to the box centre / focal; levels = 1 + log2(finest / grid_min_res)",
    }
    return levels, finest, record


def size_field(cfg: FieldConfig, camera, poses, box_min, box_max) -> tuple[FieldConfig, dict]:
    """``cfg`` with ``grid_max_res`` and ``grid_levels`` decided by the data where they are 0
    (a positive value is kept); returns the record of what was decided (``{}`` when nothing
    was: not a grid field, or both given)."""
    if cfg.encoding != "hashgrid" or (cfg.grid_max_res > 0 and cfg.grid_levels > 0):
        return cfg, {}
    levels, finest, record = grid_levels_for(camera, poses, box_min, box_max, cfg.grid_min_res)
    if cfg.grid_max_res > 0:
        finest = cfg.grid_max_res
        levels = 1 + max(0, round(math.log2(max(finest, cfg.grid_min_res) / cfg.grid_min_res)))
    elif cfg.grid_levels > 0:
        levels = cfg.grid_levels
    record.update(grid_max_res=finest, grid_levels=levels)
    return dataclasses.replace(cfg, grid_max_res=finest, grid_levels=levels), record
