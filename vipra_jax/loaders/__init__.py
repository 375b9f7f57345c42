"""Models from the config and from artifacts: each model's shape from its config section, a fresh model, and the
trained model of an artifact (LAM, image tokenizer, video model, the policy heads and the runtime `Policy`).

The layer above `models` (pure networks) that reads `config` and `artifacts`; docs/architecture.md.
"""
