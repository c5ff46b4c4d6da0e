"""Test configuration: silent rank promotion is an error everywhere in the suite."""

import jax

jax.config.update("jax_numpy_rank_promotion", "raise")
