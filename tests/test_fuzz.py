"""Property-based fuzzing of the two places outside input enters: the episode reader (random bytes, and random
mutations of a valid file) and the config parser (random keys and values). Whatever comes in, the answer is the
project's own error type naming the file or the key, never a traceback of something else."""

import tempfile
from pathlib import Path

import pytest
from episodes import make_episode
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from vipra_jax import config as C
from vipra_jax.data import EpisodeError, encode_episode, read_episode

GOOD = encode_episode(make_episode(num_steps=16, size=16, seed=0))
SETTINGS = settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])


def _read(data: bytes) -> None:
    with tempfile.TemporaryDirectory() as d:
        path = Path(d) / "ep.mcap"
        path.write_bytes(data)
        try:
            read_episode(path)
        except EpisodeError as e:
            assert str(path) in str(e), str(e)  # the message names the file


@SETTINGS
@given(st.binary(max_size=4096))
def test_random_bytes_are_refused_naming_the_file(data):
    _read(data)


@SETTINGS
@given(st.data())
def test_mutations_of_a_valid_episode_are_read_or_refused_naming_the_file(data):
    raw = bytearray(GOOD)
    for _ in range(data.draw(st.integers(1, 8))):
        kind = data.draw(st.sampled_from(["flip", "cut", "insert", "zero"]))
        at = data.draw(st.integers(0, len(raw) - 1))
        if kind == "flip":
            raw[at] ^= 1 << data.draw(st.integers(0, 7))
        elif kind == "cut":
            del raw[at : at + data.draw(st.integers(1, 64))]
        elif kind == "insert":
            raw[at:at] = data.draw(st.binary(min_size=1, max_size=32))
        else:
            raw[at : at + 16] = bytes(len(raw[at : at + 16]))
        if not raw:
            break
    _read(bytes(raw))


KEYS = st.sampled_from(C.leaf_keys()[1:]) | st.text(min_size=1, max_size=30)
VALUES = st.text(max_size=20) | st.integers().map(str) | st.floats().map(str)


@SETTINGS
@given(st.lists(st.tuples(KEYS, VALUES), max_size=4))
def test_random_overrides_give_a_config_or_a_config_error_naming_the_key(pairs):
    argv = [x for k, v in pairs for x in (f"--{k}", v)]
    try:
        C.parse_args(argv)
    except C.ConfigError as e:
        keys = [k.partition("=")[0] for k, _ in pairs]  # `--key=value` splits at the first =
        assert any(str(e).startswith(f"{k}:") for k in keys) or str(e).startswith("preset:"), str(e)


def test_the_fuzzers_see_both_outcomes():
    """Not vacuous: the mutation strategy can leave a file readable, and a wrong value is refused."""
    with tempfile.TemporaryDirectory() as d:
        (Path(d) / "ep.mcap").write_bytes(GOOD)
        assert read_episode(Path(d) / "ep.mcap").num_steps == 16
    with pytest.raises(C.ConfigError, match=r"^latent\.run\.steps: "):
        C.parse_args(["--latent.run.steps", "-1"])
