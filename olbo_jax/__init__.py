"""olbo_jax: Optimistic Lower Bound Optimization (OLBO) and its baselines in JAX on MuJoCo MJX."""

__version__ = "0.1.0"
