"""vipra-jax: ViPRA (Video Prediction for Robot Actions) in JAX."""

from vipra_jax import warp_notice

__version__ = "0.1.0"

warp_notice.install()  # mujoco-mjx's "Failed to import warp" lines: we never use its Warp backend
