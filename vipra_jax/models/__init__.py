"""Models: pure networks and what they compute with (the LAM and its parts, the image tokenizer, the video model,
the policy heads and their decoding loops, action normalisation and bins, losses, the typed batches they read).

Nothing here imports the config, the store or any layer above (docs/architecture.md); `loaders` builds them.
"""
