"""nerfvol: emission-absorption volume rendering and NeRF training in JAX.

The kernels (``composite``, the samplers, rays) are pure functions of arrays; ``nerfvol.scenes``
holds analytic scenes and their exact solver; ``nerfvol.train`` the training machinery.
"""

from nerfvol.composite import Composited, composite
from nerfvol.rays import Camera, Rays, camera_rays, intersect_box, intersect_sphere
from nerfvol.sampling import hierarchical, place_samples, stratified

__all__ = [
    "Camera",
    "Composited",
    "Rays",
    "camera_rays",
    "composite",
    "hierarchical",
    "intersect_box",
    "intersect_sphere",
    "place_samples",
    "stratified",
]
__version__ = "0.1.0"
