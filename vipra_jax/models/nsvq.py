"""Noise-substitution vector quantisation (NSVQ), as the official ViPRA code does it (docs/sources.md §1).

Training replaces the quantisation error by noise of the same norm, `out = x + ||x - q|| / (||n|| + 1e-8) * n`, so
gradients reach the encoder unchanged and the codebook only through `||x - q||`; there is no codebook or commitment
loss. Inference returns the hard code `q`. Usage counts live in the train state; codes used less than
`threshold` of the time since the last replacement are overwritten by copies of used codes (plus 1e-8 noise) on
the official step schedule, inside the jitted step (jafar's pattern, docs/sources.md §4).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jaxtyping import Array, Float, Int

EPS = 1e-8
# The official schedule (LAQ.forward): replace every `interval` steps while step lies in (start, stop].
_SCHEDULE = ((100, 1_000, 100), (1_000, 10_000, 1_000), (10_000, 40_000, 2_000), (40_000, 90_000, 3_000))
_LAST_INTERVAL = 5_000  # after 90k
OFFICIAL_MAX_UPDATE_STEP = 120_000


def nearest_code(x: Float[Array, "N D"], codebook: Float[Array, "K D"]) -> Int[Array, " N"]:
    d2 = jnp.sum(x * x, -1, keepdims=True) - 2 * x @ codebook.T + jnp.sum(codebook * codebook, -1)[None]
    return jnp.argmin(d2, axis=-1)


def quantize(
    x: Float[Array, "N D"], codebook: Float[Array, "K D"], key: Array | None
) -> tuple[Float[Array, "N D"], Int[Array, " N"]]:
    """(output, code ids). With `key` (training): the noise substitution; without: the hard codes."""
    idx = nearest_code(x, codebook)
    q = codebook[idx]
    if key is None:
        return q, idx
    noise = jax.random.normal(key, x.shape, x.dtype)
    err = _safe_norm(x - q)
    return x + err / (jnp.linalg.norm(noise, axis=-1, keepdims=True) + EPS) * noise, idx


def _safe_norm(d: Float[Array, "N D"]) -> Float[Array, "N 1"]:
    """||d|| with a finite gradient where d is exactly 0 (a latent sitting on its code: quantised deltas of still
    transitions are all equal, and a code restarted at one of them matches it exactly); equal to the plain norm
    for any ||d||^2 above 1e-30."""
    return jnp.sqrt(jnp.maximum(jnp.sum(d * d, axis=-1, keepdims=True), 1e-30))


def usage(idx: Int[Array, "..."], codebook_size: int) -> Int[Array, " K"]:
    return jnp.bincount(idx.reshape(-1), length=codebook_size).astype(jnp.int32)


def perplexity(counts: Int[Array, " K"]) -> Float[Array, ""]:
    p = counts / jnp.maximum(counts.sum(), 1)
    return jnp.exp(-jnp.sum(jnp.where(p > 0, p * jnp.log(jnp.where(p > 0, p, 1.0)), 0.0)))


def schedule(max_update_step: int) -> tuple[tuple[int, int, int], ...]:
    """The official (start, stop, interval) windows scaled to a run whose replacements stop at `max_update_step`."""
    s = max_update_step / OFFICIAL_MAX_UPDATE_STEP
    scaled = tuple((round(a * s), round(b * s), max(1, round(i * s))) for a, b, i in _SCHEDULE)
    return (*scaled, (round(90_000 * s), max_update_step, max(1, round(_LAST_INTERVAL * s))))


def replacement_due(step: Int[Array, ""], max_update_step: int) -> Array:
    """Whether codes are replaced after `step` (0 < step < max_update_step, on the scaled official schedule)."""
    due = jnp.bool_(False)
    for i, (start, stop, interval) in enumerate(schedule(max_update_step)):
        lo = step >= start if i == 0 else step > start  # the first window includes its start (step 100)
        due |= lo & (step <= stop) & (step % interval == 0)
    return due & (step > 0) & (step < max_update_step)


def replace_unused(
    codebook: Float[Array, "K D"],
    counts: Int[Array, " K"],
    key: Array,
    threshold: float,
    candidates: Float[Array, "M D"] | None = None,
) -> tuple[Float[Array, "K D"], Int[Array, " K"]]:
    """Codes whose usage fraction is below `threshold` are overwritten; counts reset.

    Without `candidates` (the official rule): copies of used codes (+1e-8 noise), used codes taken in a random
    order and tiled when fewer than the unused ones. In float32 the 1e-8 noise vanishes for code elements of
    magnitude above ~0.1, so a copy duplicates its source to within rounding and argmin's near-ties go to the lower
    index: the pair only separates if the codebook gradient (which NSVQ makes weak) moves one of them. With
    `candidates` (continuous encoder latents of the current batch), each unused code restarts at a distinct
    random latent, where the encoder's outputs actually are, so it is the nearest code of at least that latent at the
    next step. With no code used at all, every code gets the noise (copy) or a latent (candidates).
    """
    k_perm, k_noise, k_pick = jax.random.split(key, 3)
    frac = counts / jnp.maximum(counts.sum(), 1)
    unused = frac < threshold
    used = ~unused
    n_used = used.sum()
    rank = jnp.cumsum(unused) - 1  # j for each unused code
    noise = EPS * jax.random.normal(k_noise, codebook.shape, codebook.dtype)
    if candidates is None:
        # used codes first, in a random order; the j-th unused code copies used code number j mod n_used
        order = jnp.argsort(jnp.where(used, jax.random.uniform(k_perm, counts.shape), 2.0))
        source = order[jnp.where(n_used > 0, rank % jnp.maximum(n_used, 1), 0)]
        fresh = codebook[source] + noise
    else:
        # the j-th unused code takes the j-th latent of a random permutation of the candidates (distinct rows)
        perm = jax.random.permutation(k_pick, candidates.shape[0])
        fresh = candidates[perm[rank % candidates.shape[0]]].astype(codebook.dtype)
    replaced = jnp.where(unused[:, None], fresh, codebook)
    if candidates is not None:  # nothing used: every code restarts at a latent
        return replaced, jnp.zeros_like(counts)
    return jnp.where(n_used > 0, replaced, codebook + noise), jnp.zeros_like(counts)
