"""A random-weight `Policy` small enough for the CPU tests of its calls and of the server (S² frames, BPE text over
PROMPTS, a 2-layer width-32 decoder, an 8× VQ tokenizer)."""

from __future__ import annotations

from flax import nnx

from vipra_jax.loaders.policy import make_head
from vipra_jax.models.action_norm import ActionStats
from vipra_jax.models.fm_head import FlowMatching
from vipra_jax.models.text import BPETokenizer
from vipra_jax.models.transformer import TransformerShape
from vipra_jax.models.video_action_head import ActionShape
from vipra_jax.models.video_model import VideoModelShape
from vipra_jax.models.vq_tokenizer import TokenizerShape, VQTokenizer
from vipra_jax.policy.policy import Policy, TextRows

S = 24
PROMPTS = ["put carrot on plate", "stack the green block on the yellow block"]


def tiny_policy(flow_steps: int) -> Policy:
    """The policy, its weights from seed 0, `flow_steps` Euler steps a chunk."""
    bpe = BPETokenizer.train(PROMPTS, 300)
    t = TransformerShape(width=32, depth=2, heads=4, kv_heads=2, mlp_dim=64)
    shape = VideoModelShape(t, "bpe", bpe.vocab_size, 6, 16, 9, 8, 4, 14)
    model = make_head(shape, ActionShape(), rngs=nnx.Rngs(0), flow=FlowMatching(steps=flow_steps))
    tok = VQTokenizer(TokenizerShape(image_size=S, channels=8, downsample=8, levels=(4, 4)), rngs=nnx.Rngs(0))
    return Policy(model, tok, ActionStats((0.1,) * 6 + (0.0,), (2.0,) * 6 + (1.0,)), TextRows("bpe", 6, bpe))
