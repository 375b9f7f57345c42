"""vipra-jax: ViPRA (Video Prediction for Robot Actions) in JAX."""

__version__ = "0.1.0"
