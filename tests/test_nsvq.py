import jax
import jax.numpy as jnp
import numpy as np

from vipra_jax.models import nsvq


def _data(n=64, d=8, k=8, seed=0):
    kx, kc = jax.random.split(jax.random.PRNGKey(seed))
    return jax.random.normal(kx, (n, d)), jax.random.normal(kc, (k, d))


def test_noise_substitution_keeps_the_quantisation_error_norm():
    x, cb = _data()
    out, idx = nsvq.quantize(x, cb, jax.random.PRNGKey(1))
    q = cb[idx]
    np.testing.assert_allclose(jnp.linalg.norm(out - x, axis=-1), jnp.linalg.norm(x - q, axis=-1), rtol=1e-5)
    assert not np.allclose(out, q)  # noise, not the code itself, during training
    d2 = ((x[:, None] - cb[None]) ** 2).sum(-1)
    np.testing.assert_array_equal(idx, jnp.argmin(d2, -1))


def test_hard_codes_at_inference():
    x, cb = _data()
    out, idx = nsvq.quantize(x, cb, None)
    np.testing.assert_array_equal(out, cb[idx])


def test_gradients_reach_the_encoder_and_the_codebook():
    x, cb = _data()

    def f(x, cb):
        out, _ = nsvq.quantize(x, cb, jax.random.PRNGKey(2))
        return jnp.sum(out**2)

    gx, gc = jax.grad(f, argnums=(0, 1))(x, cb)
    used = np.unique(np.asarray(nsvq.nearest_code(x, cb)))
    assert float(jnp.abs(gx).min()) > 0
    assert float(jnp.linalg.norm(gc[used], axis=-1).min()) > 0  # every used code gets a gradient
    unused = np.setdiff1d(np.arange(cb.shape[0]), used)
    np.testing.assert_array_equal(gc[unused], 0.0)  # only through ||x - q||


def test_a_starved_code_is_replaced_by_a_used_one_and_counts_reset():
    cb = jnp.arange(8 * 4, dtype=jnp.float32).reshape(8, 4)
    counts = jnp.array([50, 40, 0, 30, 1, 20, 10, 0], jnp.int32)  # codes 2, 4 (1/151 < 0.015) and 7 starve
    new, reset = nsvq.replace_unused(cb, counts, jax.random.PRNGKey(0), 0.015)
    np.testing.assert_array_equal(reset, 0)
    for i in (0, 1, 3, 5, 6):
        np.testing.assert_array_equal(new[i], cb[i])
    used_rows = {tuple(np.asarray(cb[i])) for i in (0, 1, 3, 5, 6)}
    for i in (2, 4, 7):
        nearest = min(used_rows, key=lambda r: np.abs(np.asarray(new[i]) - r).max())
        np.testing.assert_allclose(new[i], nearest, atol=1e-6)  # a copy plus ~1e-8 noise
    # three starved codes copy three distinct used codes (a random order of the used ones, not one code thrice)
    assert len({tuple(np.round(np.asarray(new[i]), 4)) for i in (2, 4, 7)}) == 3
    # nothing used at all: noise only
    same, _ = nsvq.replace_unused(cb, jnp.zeros(8, jnp.int32), jax.random.PRNGKey(0), 0.015)
    np.testing.assert_allclose(same, cb, atol=1e-6)


def test_replacement_follows_the_official_schedule_and_scales_with_the_run():
    due = lambda s, m=nsvq.OFFICIAL_MAX_UPDATE_STEP: bool(nsvq.replacement_due(jnp.int32(s), m))  # noqa: E731
    assert [s for s in range(0, 1101, 50) if due(s)] == list(range(100, 1001, 100))
    assert due(2000) and due(10_000) and not due(11_000) and due(12_000) and due(42_000) and not due(44_000)
    assert due(95_000) and not due(96_000) and not due(120_000) and not due(0)
    # a run whose replacements stop at 1200 steps: the same windows at 1/100 the steps
    assert [s for s in range(0, 130) if due(s, 1200)] == [*range(1, 11), *range(20, 101, 10), 120]
    assert due(20, 1200) and not due(21, 1200) and not due(1200, 1200)


def test_perplexity_of_uniform_and_single_code_usage():
    assert np.isclose(float(nsvq.perplexity(jnp.full(8, 5))), 8.0)
    assert np.isclose(float(nsvq.perplexity(jnp.array([9, 0, 0]))), 1.0)


def test_the_official_copy_is_a_float32_duplicate_of_its_source_and_revives_nothing():
    # why the project restarts dead codes at latents: 1e-8 noise vanishes in float32 for codes of norm ~1
    cb = jax.random.normal(jax.random.PRNGKey(3), (8, 32))
    counts = jnp.array([100, 0, 0, 0, 0, 0, 0, 0], jnp.int32)
    new, _ = nsvq.replace_unused(cb, counts, jax.random.PRNGKey(0), 0.015)
    for i in range(1, 8):
        same = np.asarray(new[i] == cb[0])
        assert same.mean() > 0.6 and float(jnp.abs(new[i] - cb[0]).max()) < 1e-7  # mostly bit-equal elements
    x = cb[0] + 0.1 * jax.random.normal(jax.random.PRNGKey(4), (256, 32))
    counts_after = np.bincount(np.asarray(nsvq.nearest_code(x, new)), minlength=8)
    assert counts_after[0] >= 0.98 * 256  # near-ties go to the lowest index: the copies get (almost) nothing


def test_a_dead_code_restarts_at_a_distinct_latent_of_the_batch():
    cb = jnp.arange(8 * 4, dtype=jnp.float32).reshape(8, 4)
    counts = jnp.array([50, 40, 0, 30, 1, 20, 10, 0], jnp.int32)  # codes 2, 4 and 7 starve
    pool = jax.random.normal(jax.random.PRNGKey(1), (32, 4)) * 5
    new, reset = nsvq.replace_unused(cb, counts, jax.random.PRNGKey(0), 0.015, candidates=pool)
    np.testing.assert_array_equal(reset, 0)
    for i in (0, 1, 3, 5, 6):
        np.testing.assert_array_equal(new[i], cb[i])
    rows = [tuple(np.asarray(new[i]).tolist()) for i in (2, 4, 7)]
    pool_rows = {tuple(r) for r in np.asarray(pool).tolist()}
    assert all(r in pool_rows for r in rows) and len(set(rows)) == 3  # three different latents of the pool
    # each restarted code is now the nearest code of the latent it was put at
    for i in (2, 4, 7):
        assert int(nsvq.nearest_code(new[i][None], new)[0]) == i
    # nothing used at all: every code restarts at a latent
    fresh, _ = nsvq.replace_unused(cb, jnp.zeros(8, jnp.int32), jax.random.PRNGKey(0), 0.015, candidates=pool)
    assert all(tuple(r) in pool_rows for r in np.asarray(fresh).tolist())
