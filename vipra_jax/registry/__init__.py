"""Data-only registries (no numpy, no jax) that every layer above the root may read: tasks, stages."""
