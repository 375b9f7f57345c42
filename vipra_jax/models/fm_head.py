"""ViPRA-FM: the flow-matching action head (ViPRA's `ActionEncoder` / `action_head`, docs/sources.md §2).

H action tokens, each `MLP([Linear(a_i), sinusoid(t)])`, GELU, dropout; a linear velocity head. The action block is
causal (ViPRA) or bidirectional (pi0) by `action_attention`.

The objective, exactly as the official code: B ~ Beta(a, b), t = (1 - sigma) (1 - B) (t = 0 noise, t = 1 data, so
most samples sit near the noise end), x_t = (1 - (1 - sigma) t) eps + t a, target velocity v = a - (1 - sigma) eps,
loss = mean ||v_hat - v||^2 over the chunk. In the paper's s = 1 - t this is u_s = s eps + (1 - s) a. Sampling
integrates the velocity from noise at t = 0 to t = 1 in `steps` Euler steps over the context's KV cache.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import jax
import jax.numpy as jnp
from flax import nnx
from jaxtyping import Array, Float

from vipra_jax.models import sampling
from vipra_jax.models.batch import Actions, Observation, spec
from vipra_jax.models.transformer import KVCache
from vipra_jax.models.video_action_head import ActionShape, VideoActionHead
from vipra_jax.models.video_model import VideoModelShape


@dataclass(frozen=True)
class FlowMatching:
    beta_a: float = 1.5
    beta_b: float = 1.0
    sigma_min: float = 0.001
    steps: int = 10  # Euler steps at sampling (`eval.flow_steps`; the validation's: `finetune.val_flow_steps`)
    # Scale of the initial noise x_0 at inference (`eval.noise`): 1 samples the chunk, 0 integrates from x_0 = 0,
    # the deterministic chunk at the centre of the noise distribution ("the mean action")
    noise_scale: float = 1.0
    # Unroll the Euler loop into straight-line code: same arithmetic, no device loop. At batch 1 on a GPU the loop's
    # per-iteration condition and launches are most of a chunk's time (benchmarks/policy_latency.py --unroll-euler).
    unroll: bool = False


def sample_time(key, b: int, fm: FlowMatching):
    return (1 - fm.sigma_min) * (1 - jax.random.beta(key, fm.beta_a, fm.beta_b, (b,)))


def time_embedding(t: Float[Array, " B"], dim: int, max_period: float = 1e4) -> Float[Array, "B D"]:
    """Sinusoidal embedding of t in [0, 1] used raw (ViPRA's convention)."""
    half = dim // 2
    freqs = jnp.exp(-math.log(max_period) * jnp.arange(half, dtype=jnp.float32) / half)
    args = t[:, None].astype(jnp.float32) * freqs[None]
    return jnp.concatenate([jnp.cos(args), jnp.sin(args)], axis=-1)


def standard_normal(rng: Array, shape: tuple[int, ...]) -> Float[Array, "B ..."]:
    """N(0, 1) noise of `shape` from one key, or from one key per example ([B] keys: each row from its own)."""
    typed = jax.dtypes.issubdtype(rng.dtype, jax.dtypes.prng_key)
    if rng.ndim == (1 if typed else 2):
        return jax.vmap(lambda k: jax.random.normal(k, shape[1:]))(rng)
    return jax.random.normal(rng, shape)


class FlowMatchingHead(VideoActionHead):
    def __init__(
        self,
        video_shape: VideoModelShape,
        action: ActionShape,
        *,
        flow: FlowMatching | None = None,
        future_frame_weight: float = 1.0,
        rngs: nnx.Rngs,
    ):
        super().__init__(video_shape, action, future_frame_weight=future_frame_weight, rngs=rngs)
        self.flow = flow or FlowMatching()
        d = video_shape.transformer.width
        self.action_in = nnx.Linear(action.action_dim, d // 2, rngs=rngs)
        self.action_mlp1 = nnx.Linear(d // 2 + d // 2, d, rngs=rngs)
        self.action_mlp2 = nnx.Linear(d, d, rngs=rngs)
        self.action_out = nnx.Linear(d, action.action_dim, rngs=rngs)

    @classmethod
    def create(cls, video_shape, action, *, rngs, flow=None, bins=None, future_frame_weight=1.0):
        del bins  # FM regresses continuous actions
        return cls(video_shape, action, flow=flow, future_frame_weight=future_frame_weight, rngs=rngs)

    @property
    def action_tokens(self) -> int:
        return self.action.horizon

    @property
    def causal_actions(self) -> bool:
        return self.action.action_attention == "causal"

    def actions_spec(self, batch_size: int) -> Actions:
        return Actions(spec((batch_size, self.action.horizon, self.action.action_dim), "float32"))

    def embed_noisy_actions(
        self, x: Float[Array, "B H A"], t: Float[Array, " B"], key: Array | None = None
    ) -> Float[Array, "B H D"]:
        d = self.video.shape.transformer.width
        a = self.action_in(x)
        te = jnp.broadcast_to(time_embedding(t, d // 2)[:, None], a.shape)
        h = jax.nn.gelu(self.action_mlp1(jnp.concatenate([a, te], axis=-1)))
        if key is not None and self.action.dropout > 0:  # training
            keep = jax.random.bernoulli(key, 1 - self.action.dropout, h.shape)
            h = jnp.where(keep, h / (1 - self.action.dropout), 0.0)
        return self.action_mlp2(h)

    def velocity(self, cache: KVCache, x: Float[Array, "B H A"], t: Float[Array, " B"]) -> Float[Array, "B H A"]:
        """The velocity field at (x, t) given the context cache (one suffix pass)."""
        return self.action_out(self.suffix(cache, self.embed_noisy_actions(x, t))).astype(jnp.float32)

    def integrate(self, cache: KVCache, noise: Float[Array, "B H A"]) -> Float[Array, "B H A"]:
        """From x_0 = noise to the action chunk at t = 1; one suffix pass against the context cache per step."""
        return sampling.euler_integrate(
            lambda x, t: self.velocity(cache, x, t), noise, self.flow.steps, self.flow.unroll
        )

    def integrate_uncached(self, obs: Observation, noise: Float[Array, "B H A"]) -> Float[Array, "B H A"]:
        """The same integrator recomputing the context at every step (the reference the cache must match); +SP3
        reads the future frame from `obs.future`."""
        sp3 = self.action.future_frame_loss

        def field(x, t):
            h, _ = self.full_forward(obs, self.embed_noisy_actions(x, t), with_future=sp3)
            return self.action_out(h).astype(jnp.float32)

        return sampling.euler_integrate(field, noise, self.flow.steps, self.flow.unroll)

    def compute_loss(self, rng: Array, obs: Observation, actions: Actions) -> tuple[Float[Array, ""], dict]:
        fm = self.flow
        k_t, k_eps, k_drop = jax.random.split(rng, 3)
        a = actions.chunk.astype(jnp.float32)
        t = sample_time(k_t, a.shape[0], fm)
        eps = jax.random.normal(k_eps, a.shape)
        x_t = (1 - (1 - fm.sigma_min) * t)[:, None, None] * eps + t[:, None, None] * a
        target = a - (1 - fm.sigma_min) * eps
        sp3 = self.action.future_frame_loss
        h, aux = self.full_forward(obs, self.embed_noisy_actions(x_t, t, k_drop), with_future=sp3)
        v = self.action_out(h).astype(jnp.float32)
        metrics = {}
        loss = metrics["fm"] = jnp.mean((v - target) ** 2)
        return self.add_future_loss(obs, aux, loss, metrics)

    def sample_actions(self, rng: Array, obs: Observation) -> Float[Array, "B H A"]:
        cache, _, _ = self.context(obs)
        noise = standard_normal(rng, (obs.batch_size, self.action.horizon, self.action.action_dim))
        return self.integrate(cache, self.flow.noise_scale * noise)
