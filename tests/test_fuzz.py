"""Property-based fuzzing of every class of outside input: the episode reader (random bytes, and random mutations of
a valid file), the config parser (random keys and values), the store (random user files around real artifacts:
`gc` keeps every one, in place or in quarantine), manifests (random edits: corrupt, never a traceback) and server
requests (random maps through the wire). Whatever comes in, the answer is the project's own error type naming the
file, key or field, never a traceback of something else."""

import tempfile
from pathlib import Path

import numpy as np
import pytest
from episodes import make_episode
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from vipra_jax import config as C
from vipra_jax.code_version import CodeVersion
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


# ---------------------------------------------------------------- the store: gc never deletes a user's file
NAMES = st.sampled_from(["videos", "latent", "photos", "notes", "0123456789abcdef", "fedcba9876543210", "a.txt"])
USER_TREES = st.lists(st.lists(NAMES, min_size=1, max_size=3), min_size=1, max_size=6)


def _user_files(root: Path, trees) -> dict[str, bytes]:
    """Plant a user's files at random paths (some shaped like `<stage>/<16 hex>/`), each with its own bytes."""
    planted = {}
    for i, parts in enumerate(trees):
        path = root.joinpath(*parts[:-1], f"{parts[-1]}-{i}.user")
        if any(p.is_file() for p in [root.joinpath(*parts[:k]) for k in range(1, len(parts))]):
            continue
        path.parent.mkdir(parents=True, exist_ok=True)
        planted[str(path.relative_to(root))] = f"user file {i} at {path.relative_to(root)}".encode()
        path.write_bytes(planted[str(path.relative_to(root))])
    return planted


def _all_bytes(root: Path) -> set[bytes]:
    return {p.read_bytes() for p in root.rglob("*") if p.is_file()}


@SETTINGS
@given(trees=USER_TREES, marked=st.booleans(), keep=st.sampled_from([None, 1]), work=st.booleans())
def test_gc_keeps_every_user_file_in_place_or_in_quarantine(trees, marked, keep, work):
    from vipra_jax.artifacts import ArtifactError, Store

    with tempfile.TemporaryDirectory() as d:
        root = Path(d)
        store = Store(root)
        if marked:
            for n in (1, 2):
                store.build("latent", 1, {"n": n}, {}, 0, _produce, code=CODE)
        planted = _user_files(root, trees)
        before = {p: root.joinpath(p).read_bytes() for p in planted}
        try:
            store.gc(keep=keep, work=work, legacy=True)
        except ArtifactError as e:
            assert not marked and "not marked as an artifact store" in str(e)
            assert {p: root.joinpath(p).read_bytes() for p in planted} == before  # nothing moved either
            return
        assert marked
        kept = _all_bytes(root)
        assert all(content in kept for content in before.values())  # in place, or moved into .quarantine/


def _produce(build_dir: Path) -> dict:
    (build_dir / "weights.bin").write_bytes(b"weights")
    return {"loss": 0.5}


CODE = CodeVersion("tests.toy", {"tests.toy": "1" * 64})  # what a test's `produce` stands for


# ---------------------------------------------------------------- manifests: any edit is corrupt, never a traceback
JSON = st.recursive(
    st.none() | st.booleans() | st.integers(-(2**40), 2**40) | st.floats(allow_nan=False) | st.text(max_size=8),
    lambda inner: st.lists(inner, max_size=3) | st.dictionaries(st.text(max_size=6), inner, max_size=3),
    max_leaves=8,
)


@SETTINGS
@given(data=st.data())
def test_an_edited_manifest_is_corrupt_or_unchanged_and_never_a_traceback(data):
    import json

    from vipra_jax.artifacts import ArtifactCorrupted, Store

    with tempfile.TemporaryDirectory() as d:
        store = Store(d)
        art, _ = store.build("latent", 1, {"n": 1}, {}, 0, _produce, code=CODE)
        mpath = art.path / "manifest.json"
        original = mpath.read_bytes()
        how = data.draw(st.sampled_from(["field", "drop", "whole", "bytes", "cut"]))
        m = json.loads(original)
        if how == "field":
            m[data.draw(st.sampled_from(sorted(m)))] = data.draw(JSON)
            new = json.dumps(m).encode()
        elif how == "drop":
            del m[data.draw(st.sampled_from(sorted(m)))]
            new = json.dumps(m).encode()
        elif how == "whole":
            new = json.dumps(data.draw(JSON)).encode()
        elif how == "bytes":
            new = data.draw(st.binary(max_size=64))
        else:
            # a fraction of the length: the manifest's own length varies (build_seconds), hypothesis' draws must not
            new = original[: len(original) * data.draw(st.integers(0, 1000)) // 1000]
        mpath.write_bytes(new)
        try:
            store.load("latent", art.id)
            assert new == original
        except ArtifactCorrupted as e:  # any byte changed: the manifest's digest (or its parse) says so
            assert new != original and (str(art.path) in str(e) or "latent/" in str(e)), str(e)
        assert store.list() == [] or new == original  # an unreadable manifest is never listed as an artifact


# ---------------------------------------------------------------- server requests: a Request or one RequestError
S = 8
ARRAYS = st.tuples(
    st.sampled_from([np.uint8, np.float32, np.float64, np.int64, np.uint32, np.bool_]),
    st.sampled_from([(2, S, S, 3), (S, S, 3), (8,), (7,), (2,), (2, S, S), ()]),
    st.sampled_from([0.0, 1.0, np.nan, np.inf, 300.0]),
).map(lambda t: np.full(t[1], t[2] if np.dtype(t[0]).kind == "f" else 1, t[0]))
REQUEST_VALUES = ARRAYS | st.text(max_size=5) | st.integers(-5, 2**33) | st.booleans() | st.none()
REQUEST_KEYS = st.sampled_from(["images", "image", "prompt", "state", "rng", "seed", "reset", "imgs"])


@SETTINGS
@given(st.dictionaries(REQUEST_KEYS, REQUEST_VALUES, max_size=5))
def test_random_requests_give_a_request_or_one_line_naming_the_field(msg):
    from vipra_jax.serving.request import RequestError, parse_request
    from vipra_jax.serving.wire import WireError, packb, unpackb

    try:
        decoded = unpackb(packb(msg))  # through the wire, as the server receives it
    except WireError as e:
        assert str(e).startswith("message: "), str(e)
        return
    try:
        req = parse_request(decoded, S)
    except RequestError as e:
        text = str(e)
        assert text.startswith("observation") and "\n" not in text, text
        state = decoded.get("state") if isinstance(decoded, dict) else None
        if "non-finite" in text:  # said only of a state that has a non-finite value
            assert isinstance(state, np.ndarray) and not np.isfinite(state).all(), text
        return
    assert req.image.shape == (S, S, 3) and req.image.dtype == np.uint8 and isinstance(req.prompt, str)


def test_a_finite_7_element_state_is_not_called_non_finite():
    from vipra_jax.serving.request import RequestError, parse_request

    f = np.zeros((2, S, S, 3), np.uint8)
    with pytest.raises(RequestError, match=r"^observation\.state: expected finite float \[8\] .*got float64 \[7\]$"):
        parse_request({"images": f, "prompt": "x", "state": np.zeros(7)}, S)
    with pytest.raises(RequestError, match=r"got float64 \[8\] with non-finite values$"):
        parse_request({"images": f, "prompt": "x", "state": np.full(8, np.inf)}, S)
