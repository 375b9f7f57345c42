"""The runtime policy: `Policy.act(obs) -> actions`, a trained head with its tokenizer, action statistics and text
rows (the heads, decoding loops and action bins are in `models`; building one from an artifact is `loaders`)."""
