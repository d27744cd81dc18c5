"""ceril_jax: continuous event-based reinforcement learning in JAX."""

__version__ = "0.1.0"
