"""nerfvol: emission-absorption volume rendering and NeRF training in JAX.

The kernels (``composite``, the samplers, rays) are pure functions of arrays; ``nerfvol.render``
marches any field through them; ``nerfvol.scenes`` holds analytic scenes and their exact
solver; ``nerfvol.train`` the training machinery.

The re-exports below are loaded on first use, so ``import nerfvol.devices`` (which must run
before jax starts) does not import jax.
"""

from nerfvol._lazy import getattr_for

_EXPORTS = {
    "Camera": "nerfvol.rays",
    "Composited": "nerfvol.composite",
    "Rays": "nerfvol.rays",
    "camera_rays": "nerfvol.rays",
    "composite": "nerfvol.composite",
    "hierarchical": "nerfvol.sampling",
    "intersect_box": "nerfvol.rays",
    "intersect_sphere": "nerfvol.rays",
    "place_samples": "nerfvol.sampling",
    "render_rays": "nerfvol.render",
    "Renderer": "nerfvol.render",
    "stratified": "nerfvol.sampling",
}

__all__ = sorted(_EXPORTS)
__version__ = "0.1.0"


__getattr__ = getattr_for(__name__, globals(), _EXPORTS)
