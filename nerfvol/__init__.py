"""nerfvol: emission-absorption volume rendering and NeRF training in JAX."""
