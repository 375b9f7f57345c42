"""Shared training machinery: optimiser, train state and step, sharding, checkpoints, metric logs, the loop."""
