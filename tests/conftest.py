"""Test configuration: silent rank promotion is an error everywhere in the suite; the
fixtures of nerfvol.testing's pytest plugin (also an installed ``pytest11`` entry point of
the same name, which pytest then loads only once)."""

import jax

pytest_plugins = ["nerfvol.testing.plugin"]

jax.config.update("jax_numpy_rank_promotion", "raise")
