"""zson_jax: a JAX trainer for zero-shot object-goal navigation (SSNet) on the real iTHOR scenes."""

__version__ = "0.1.0"
