"""Config + scene (or data) -> the static renderer and field shape: every "auto" decided here.

``resolve(cfg, scene)`` is the one place where a config's derived choices are made (view
branch, bounds, near/far, empty-space skipping); ``grid_rule`` says how a skipping run learns
its occupancy grid. Nothing here trains: ``nerfvol.train`` takes what this module decides.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from nerfvol import occupancy
from nerfvol.config import Config, ConfigError, unused_keys
from nerfvol.field import FieldConfig
from nerfvol.render import Renderer


def resolve(cfg: Config, scene) -> tuple[Renderer, FieldConfig]:
    """Static renderer and field shape for ``cfg`` on ``scene`` ("auto" values decided here).

    - ``field.viewdirs = "auto"``: a view-direction branch only if the scene is not isotropic.
    - ``sampling.bounds = "auto"`` or ``"box"``: sample per ray inside the scene's bounds box;
      ``sampling.near/far`` must then be left at 0 (they would be ignored: an error says so).
      ``"global"`` uses one near/far for every ray: each of ``sampling.near`` and
      ``sampling.far`` that is set (> 0) is used as given, the other is derived from the
      camera rig's distance to the box (radius -/+ half the box diagonal).
    - ``sampling.skip = "auto"``: empty-space skipping where it applies (box bounds, rule
      "constant", no fine pass) and the scene holds no faint matter that it would drop (see
      :func:`_has_faint_matter`: the fog and blob scenes), none otherwise. Measured
      (``benchmarks/skipping.json``, ``training.json``, same budget): ``num_samples``
      evaluations chosen among ``4 num_samples`` candidates in occupied cells end higher than
      the same budget spread uniformly (at a lower step rate): for the grid field on the
      default, shell and mixed scenes, for the PE field on the default scene; and much lower
      on the fog scene, whose 1e-2 fog is below the grid's density threshold (~0.4), and on
      the blob scene, whose Gaussian tails are. ``"grid"`` turns it on for any scene (an
      error says why where it cannot apply), ``"none"`` marches ``num_samples`` uniform
      samples.
    - A key set away from its default that has no effect on this run (another encoding's,
      the skipping keys where skipping cannot apply, ``num_dir_freqs`` without a view branch:
      ``config.unused_keys``) is a ``ConfigError`` saying why.
    """
    s, f = cfg.sampling, cfg.field
    viewdirs = (not scene.requirements.isotropic) if f.viewdirs == "auto" else bool(f.viewdirs)
    box_min, box_max = (tuple(float(v) for v in b) for b in scene.bounds)
    use_box = s.bounds in ("auto", "box")
    near, far = s.near, s.far
    if use_box and (near > 0 or far > 0):
        raise ConfigError(
            f"sampling.near = {near} / sampling.far = {far} are only used with "
            f'sampling.bounds = "global"; with bounds = "{s.bounds}" every ray is sampled on '
            'its segment inside the scene box. Set bounds = "global" or remove near/far.'
        )
    if not use_box:
        half_diag = 0.5 * _diagonal(box_min, box_max)
        if near <= 0:
            near = max(scene.rig.radius - half_diag, 0.0)
        if far <= 0:
            far = scene.rig.radius + half_diag
        if not near < far:
            raise ConfigError(
                f"sampling.near ({near}) must be < sampling.far ({far}) for global bounds"
            )
    can_skip = use_box and s.rule == "constant" and s.num_fine == 0
    if s.skip == "grid" and not can_skip:
        raise ConfigError(
            'sampling.skip = "grid" needs box bounds, rule = "constant" and num_fine = 0; got '
            f"bounds = {s.bounds!r}, rule = {s.rule!r}, num_fine = {s.num_fine}"
        )
    auto_candidates = s.skip_candidates or 4 * s.num_samples
    skip = s.skip == "grid" or (
        s.skip == "auto"
        and can_skip
        and not _has_faint_matter(scene, box_min, box_max, auto_candidates, s.grid_threshold)
    )
    candidates = auto_candidates if skip else 0
    if skip and candidates < s.num_samples:
        raise ConfigError(
            f"sampling.skip_candidates ({candidates}) must be >= sampling.num_samples "
            f"({s.num_samples}): the evaluated samples are chosen among the candidates"
        )
    renderer = Renderer(
        box_min=box_min,
        box_max=box_max,
        background=tuple(float(v) for v in scene.background),
        num_samples=s.num_samples,
        num_fine=s.num_fine,
        rule=s.rule,
        placement=s.placement,
        use_box_bounds=use_box,
        near=float(near),
        far=float(far),
        skip_candidates=candidates,
        skip_packing=s.skip_packing,
    )
    field_cfg = dataclasses.replace(f, viewdirs=viewdirs)
    unused = unused_keys(dataclasses.replace(cfg, field=field_cfg), s.skip != "none" and can_skip)
    if unused:
        raise ConfigError("; ".join(unused))
    return renderer, field_cfg


FAINT_MATTER_TOLERANCE = 1e-2  # colour change auto skipping accepts from skipped faint matter


def _has_faint_matter(scene, box_min, box_max, candidates: int, threshold: float) -> bool:
    """Whether skipping could drop visible matter of ``scene``: density below the threshold
    ``sigma_th`` of the grid ``grid_rule`` would learn is skipped. A hard primitive whose
    density is below it is skipped whole; a Gaussian blob's tails are below it wherever they
    reach. Along a chord of length ``d_k`` through primitive k that removes an optical depth
    of at most ``min(sigma_k, sigma_th) d_k`` (``d_k`` bounded by the primitive's box diagonal
    and the scene's; the scene's for a blob), so a colour channel changes by at most
    ``1 - exp(-sum_k ...)``; ``sigma_th`` is :func:`grid_rule`'s, for the same marching step
    (box diagonal over the candidate count). True when that bound exceeds ``FAINT_MATTER_TOLERANCE`` (a 40 dB PSNR ceiling): the fog
    scene's 1e-2 box (bound ~0.05) and the blob scenes (measured: skipping cost them ~19 dB),
    not the mixed scene's 1e-3 haze (~0.005). A dataset folder has no primitives: False."""
    prims = getattr(scene, "primitives", ())
    if not prims or threshold <= 0:
        return False
    diag = _diagonal(box_min, box_max)
    rule = occupancy.UpdateRule(step_size=diag / candidates, threshold=threshold)
    sigma_th = rule.density_threshold
    tau = 0.0
    for p in prims:
        # A soft primitive's tails reach across the box, below any threshold; a hard one is
        # skipped only if its whole density is below it, on a chord inside its own box.
        if 0 < float(p.sigma) and (not p.hard or float(p.sigma) < sigma_th):
            chord = min(_diagonal(*p.aabb()), diag) if p.hard else diag
            tau += min(float(p.sigma), sigma_th) * chord
    return -np.expm1(-tau) > FAINT_MATTER_TOLERANCE


def _diagonal(lo, hi) -> float:
    return float(np.linalg.norm(np.subtract(hi, lo)))


def grid_rule(cfg: Config, renderer: Renderer) -> occupancy.UpdateRule | None:
    """How the training step learns the occupancy grid (None without skipping). The marching
    step the opacity threshold refers to is the box diagonal over the candidate count: the
    longest candidate interval any ray can have (so the density threshold is the lowest)."""
    if not renderer.skip:
        return None
    s = cfg.sampling
    return occupancy.UpdateRule(
        step_size=_diagonal(renderer.box_min, renderer.box_max) / renderer.skip_candidates,
        threshold=s.grid_threshold,
        decay=s.grid_decay,
        warmup=s.grid_warmup,
        every=s.grid_update_every,
    )
