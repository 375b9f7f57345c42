"""The per-call host work of `Policy.act`: one compiled call per batch size, no weight flattening, host-built keys."""

import sys

import jax
import numpy as np
import pytest

from tests.tiny_policy import PROMPTS, S, tiny_policy
from vipra_jax.policy import policy as policy_lib
from vipra_jax.policy.policy import Policy, seed_key


@pytest.fixture(scope="module")
def policy() -> Policy:
    return tiny_policy(flow_steps=3)


def _frames(b: int, seed: int) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 256, (b, 2, S, S, 3), dtype=np.uint8)


def test_calls_of_one_batch_size_never_retrace(policy, monkeypatch):
    """New frames, seeds (int, numpy int, device or host key) and instructions at a batch size reuse its one trace;
    a new batch size traces once."""
    policy.act(_frames(2, 0), PROMPTS, seed=0)  # batch 2 traced (here or by an earlier test)
    traces = []
    chunk = policy.chunk
    monkeypatch.setattr(policy, "chunk", lambda *a: traces.append(1) or chunk(*a))  # runs only while tracing
    for i in range(8):
        seed = [i, np.int64(i), jax.random.PRNGKey(i), np.array([0, i], np.uint32)][i % 4]
        a = policy.act(_frames(2, i), [PROMPTS[i % 2], PROMPTS[(i + 1) % 2]], seed=seed)
        assert a.shape == (2, 14, 7) and np.isfinite(a).all()
    assert traces == []
    policy.act(_frames(3, 0), PROMPTS + PROMPTS[:1], seed=0)
    policy.act(_frames(3, 1), PROMPTS[:1] + PROMPTS, seed=1)
    assert traces == [1]


def test_act_flattens_no_weight_state_per_call(policy):
    """The nnx weight state is flattened once at load: a call of `act` runs none of flax's State flatteners."""
    from flax.nnx import statelib

    flatteners = {statelib._state_flatten.__code__, statelib._state_flatten_with_keys.__code__}
    policy.act(_frames(1, 0), PROMPTS[:1], seed=0)  # compile outside the count
    calls = []

    def count(frame, event, arg):
        if event == "call" and frame.f_code in flatteners:
            calls.append(frame.f_code.co_name)

    sys.setprofile(count)
    try:
        for i in range(3):
            policy.act(_frames(1, i), PROMPTS[:1], seed=i)
    finally:
        sys.setprofile(None)
    assert calls == []
    sys.setprofile(count)  # and the hook does see a flatten of the state
    try:
        jax.tree.flatten(policy.weights)
    finally:
        sys.setprofile(None)
    assert calls, "the profiler hook saw no State flatten: the check above proves nothing"


def test_host_seed_keys_are_jaxs_and_give_jaxs_samples(policy):
    for seed in (0, 1, 7, 2**31 - 1, 2**31, 2**32 - 1):
        np.testing.assert_array_equal(seed_key(seed), np.asarray(jax.random.PRNGKey(seed)))
    np.testing.assert_array_equal(seed_key(-1), np.asarray(jax.random.PRNGKey(-1)))  # through JAX
    frames = _frames(2, 4)
    np.testing.assert_array_equal(
        policy.act(frames, PROMPTS, seed=5), policy.act(frames, PROMPTS, seed=jax.random.PRNGKey(5))
    )


def test_device_text_rows_equal_the_host_rows_and_stay_bounded(policy):
    got = policy.device_text_rows(PROMPTS)
    assert all(isinstance(x, jax.Array) for x in jax.tree.leaves(got))
    for a, b in zip(jax.tree.leaves(got), jax.tree.leaves(policy.text_rows(PROMPTS)), strict=True):
        np.testing.assert_array_equal(np.asarray(a), b)
    assert policy.device_text_rows(list(PROMPTS)) is got  # kept, not rebuilt
    for i in range(policy_lib.TEXT_CACHE + 3):
        policy.device_text_rows([f"prompt {i}"])
        assert len(policy._device_text) <= policy_lib.TEXT_CACHE
