import base64
import io
import json

import cv2
import numpy as np
import pytest
from episodes import make_episode
from mcap.reader import make_reader
from mcap.writer import Writer

from vipra_jax.data import Episode, EpisodeError, EpisodeMeta, encode_episode, read_episode, write_episode
from vipra_jax.data.episode import METADATA_NAME
from vipra_jax.data.mcap_io import encode_png


@pytest.fixture(scope="module")
def episode():
    return make_episode(num_steps=100, size=64, seed=0)


@pytest.fixture(scope="module")
def good_bytes(episode):
    return encode_episode(episode)


def test_round_trip_100_steps_64px(tmp_path, episode):
    path = write_episode(tmp_path / "ep.mcap", episode)  # png by default: lossless
    back = read_episode(path)
    assert back.frames.shape == (100, 64, 64, 3) and back.frames.dtype == np.uint8
    np.testing.assert_array_equal(back.frames, episode.frames)
    np.testing.assert_array_equal(back.actions, episode.actions)  # bit-exact
    np.testing.assert_array_equal(back.proprio, episode.proprio)
    assert back.actions.dtype == np.float32
    assert back.meta == episode.meta


def test_jpeg_round_trip_100_steps_64px(tmp_path, episode):
    path = write_episode(tmp_path / "ep.mcap", episode, frame_format="jpeg")
    back = read_episode(path)
    assert back.frames.shape == (100, 64, 64, 3) and back.frames.dtype == np.uint8
    err = np.abs(back.frames.astype(np.int16) - episode.frames.astype(np.int16))
    assert err.mean() < 1.5 and np.percentile(err, 99.9) <= 16  # JPEG q90 on smooth images
    assert not np.array_equal(back.frames, episode.frames)  # it really went through JPEG
    np.testing.assert_array_equal(back.actions, episode.actions)  # bit-exact
    np.testing.assert_array_equal(back.proprio, episode.proprio)
    assert back.actions.dtype == np.float32
    assert back.meta == episode.meta


def test_plain_mcap_reader_sees_foxglove_images_and_metadata(tmp_path, episode, good_bytes):
    with io.BytesIO(good_bytes) as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        topics = {ch.topic: summary.schemas[ch.schema_id].name for ch in summary.channels.values()}
        assert topics == {
            "/camera/3rd_view": "foxglove.CompressedImage",
            "/action": "vipra.Action",
            "/proprio": "vipra.Proprio",
        }
        assert summary.statistics.message_count == 300
        assert summary.chunk_indexes and {c.compression for c in summary.chunk_indexes} == {"zstd"}
        (meta,) = [m.metadata for m in reader.iter_metadata()]
        assert meta["instruction"] == "stack the green block on the yellow block" and meta["num_steps"] == "100"
        images = [(ch.topic, json.loads(m.data)) for _, ch, m in reader.iter_messages(topics=["/camera/3rd_view"])]
    assert len(images) == 100 and images[3][1]["format"] == "png" and images[3][1]["frame_id"] == "3rd_view"
    assert images[5][1]["timestamp"] == {"sec": 1, "nsec": 0}  # 5 Hz
    frame = cv2.imdecode(np.frombuffer(base64.b64decode(images[3][1]["data"]), np.uint8), cv2.IMREAD_COLOR)
    np.testing.assert_array_equal(frame[..., ::-1], episode.frames[3])  # any PNG decoder gets the pixels back


def test_jpeg_is_still_selectable_and_says_so(episode):
    with io.BytesIO(encode_episode(episode, frame_format="jpeg")) as f:
        msg = json.loads(next(make_reader(f).iter_messages(topics=["/camera/3rd_view"]))[2].data)
    assert msg["format"] == "jpeg" and base64.b64decode(msg["data"])[:3] == b"\xff\xd8\xff"


@pytest.mark.parametrize("frame_format", ["png", "jpeg"])
def test_encoding_is_deterministic_and_compressed(episode, good_bytes, frame_format):
    first = encode_episode(episode, frame_format=frame_format)
    assert encode_episode(episode, frame_format=frame_format) == first
    assert (first == good_bytes) == (frame_format == "png")  # png is the default
    raw = episode.frames.nbytes + episode.actions.nbytes + episode.proprio.nbytes
    assert len(first) < raw / 4


def test_png_frame_bytes_are_identical_across_encodes():
    frame = np.random.default_rng(0).integers(0, 256, (64, 64, 3), dtype=np.uint8)  # noise: the hardest case
    a, b = encode_png(frame), encode_png(frame.copy())
    assert a == b and a[:8] == b"\x89PNG\r\n\x1a\n"
    np.testing.assert_array_equal(cv2.imdecode(np.frombuffer(a, np.uint8), cv2.IMREAD_COLOR)[..., ::-1], frame)


def test_unknown_frame_format_is_refused_on_write(episode):
    with pytest.raises(EpisodeError, match=r"frame_format: expected one of \['png', 'jpeg'\], got 'webp'"):
        encode_episode(episode, frame_format="webp")


def test_actionless_video_round_trip(tmp_path):
    ep = make_episode(num_steps=12, size=32, actions=False, proprio_dim=0)
    back = read_episode(write_episode(tmp_path / "video.mcap", ep))
    assert back.actions is None and back.proprio is None and back.frames.shape == (12, 32, 32, 3)
    assert back.meta.embodiment == "human_proxy"


def test_writer_refuses_to_overwrite(tmp_path, episode):
    path = write_episode(tmp_path / "ep.mcap", episode)
    before = path.read_bytes()
    with pytest.raises(FileExistsError, match="refusing to overwrite"):
        write_episode(path, make_episode(num_steps=5, seed=3))
    assert path.read_bytes() == before


@pytest.mark.parametrize(
    "change,fragment",
    [
        (dict(actions=np.full((4, 7), np.nan, np.float32)), "actions: non-finite value nan at step 0, dim 0"),
        (dict(actions=np.zeros((3, 7), np.float32)), "actions: expected float32 [4, D]"),
        (dict(actions=np.zeros((4, 7), np.float64)), "actions: expected float32"),
        (dict(frames=np.zeros((4, 8, 8), np.uint8)), "frames: expected uint8 [T, H, W, 3]"),
        (dict(proprio=np.array([[np.inf]] * 4, np.float32)), "proprio: non-finite value inf"),
    ],
)
def test_bad_arrays_are_refused_in_memory(change, fragment):
    good = dict(
        frames=np.zeros((4, 8, 8, 3), np.uint8),
        actions=np.zeros((4, 7), np.float32),
        proprio=None,
        meta=EpisodeMeta("t", "i", "widowx250s", 5.0, 0, True),
    )
    with pytest.raises(EpisodeError) as e:
        Episode(**{**good, **change})
    assert fragment in str(e.value)


def test_bad_metadata_types_are_refused_in_memory():
    with pytest.raises(EpisodeError, match="meta.seed: expected int, got '3'"):
        Episode(np.zeros((1, 8, 8, 3), np.uint8), None, None, EpisodeMeta("t", "i", "e", 5.0, "3", True))
    with pytest.raises(EpisodeError, match="meta.fps: expected > 0"):
        Episode(np.zeros((1, 8, 8, 3), np.uint8), None, None, EpisodeMeta("t", "i", "e", 0.0, 3, True))


# ------------------------------------------------------------------ damaged files, made with the plain mcap writer


def rewrite(src: bytes, *, meta=None, drop_meta=False, drop_topics=(), schema_names=None, edit=None) -> bytes:
    """Copy an MCAP file record by record, changing one thing."""
    reader = make_reader(io.BytesIO(src))
    summary = reader.get_summary()
    out = io.BytesIO()
    w = Writer(out)
    w.start(profile="", library="test")
    chan = {}
    for cid, ch in summary.channels.items():
        if ch.topic in drop_topics:
            continue
        schema = summary.schemas[ch.schema_id]
        name = (schema_names or {}).get(ch.topic, schema.name)
        chan[cid] = w.register_channel(
            ch.topic, ch.message_encoding, w.register_schema(name, schema.encoding, schema.data)
        )
    for m in reader.iter_metadata():
        if not drop_meta:  # a None in `meta` deletes that field
            merged = {**m.metadata, **(meta or {})}
            w.add_metadata(m.name, {k: v for k, v in merged.items() if v is not None})
    for _, ch, msg in reader.iter_messages():
        if msg.channel_id in chan:
            data = edit(ch.topic, msg.sequence, msg.data) if edit else msg.data
            w.add_message(
                chan[msg.channel_id],
                log_time=msg.log_time,
                publish_time=msg.publish_time,
                data=data,
                sequence=msg.sequence,
            )
    w.finish()
    return out.getvalue()


def nan_action_at_10(topic, seq, data):
    if topic != "/action" or seq != 10:
        return data
    msg = json.loads(data)
    msg["action"][2] = float("nan")
    return json.dumps(msg).encode()  # Python writes the non-standard token NaN


def smaller_image(topic, seq, data):
    if topic != "/camera/3rd_view":
        return data
    msg = json.loads(data)
    img = cv2.imdecode(np.frombuffer(base64.b64decode(msg["data"]), np.uint8), cv2.IMREAD_COLOR)
    msg["data"] = base64.b64encode(cv2.imencode(".png", cv2.resize(img, (48, 64)))[1].tobytes()).decode()
    return json.dumps(msg).encode()


def image_field(field, value, at_step=7):
    """An edit that sets the image message's `field` to `value` at one step."""

    def edit(topic, seq, data):
        if topic != "/camera/3rd_view" or seq != at_step:
            return data
        return json.dumps({**json.loads(data), field: value}).encode()

    return edit


JPEG_DATA = base64.b64encode(cv2.imencode(".jpg", np.zeros((64, 64, 3), np.uint8))[1].tobytes()).decode()


@pytest.mark.parametrize(
    "make_bad,fragment",
    [
        (lambda b: b[: len(b) // 2], "truncated MCAP file"),
        (lambda b: b[:-3], "truncated MCAP file"),
        (lambda b: b"PK\x03\x04" + b[4:], "not an MCAP file"),
        (lambda b: rewrite(b, drop_meta=True), f"metadata {METADATA_NAME!r}: expected exactly one record, found 0"),
        (lambda b: rewrite(b, meta={"instruction": None}), "metadata 'vipra.episode': missing field 'instruction'"),
        (lambda b: rewrite(b, meta={"seed": "three"}), "field 'seed': expected int, got 'three'"),
        (lambda b: rewrite(b, meta={"schema_version": "9"}), "schema_version 9, this reader knows 1"),
        (
            lambda b: rewrite(b, schema_names={"/camera/3rd_view": "sensor_msgs/Image"}),
            "/camera/3rd_view: wrong schema: expected one of foxglove.CompressedImage (jsonschema/json), "
            "foxglove.CompressedImage (protobuf/protobuf), foxglove.RawImage (jsonschema/json)",
        ),
        (lambda b: rewrite(b, drop_topics=("/action",)), "/action: channel missing"),
        (lambda b: rewrite(b, edit=nan_action_at_10), "/action: step 10: non-finite value in 'action'"),
        (lambda b: rewrite(b, meta={"image_width": "48"}), "/camera/3rd_view: step 0: wrong image size 64x64"),
        (lambda b: rewrite(b, edit=smaller_image), "/camera/3rd_view: step 0: wrong image size 48x64"),
        (
            lambda b: rewrite(b, edit=image_field("format", "webp")),
            "/camera/3rd_view: step 7: field 'format': expected one of ['png', 'jpeg'], got 'webp'",
        ),
        (
            lambda b: rewrite(b, edit=image_field("data", JPEG_DATA)),
            "/camera/3rd_view: step 7: field 'format' says 'png', but 'data' is not png data",
        ),
        (
            lambda b: rewrite(b, edit=image_field("data", base64.b64encode(b"\x89PNG\r\n\x1a\nbroken").decode())),
            "/camera/3rd_view: step 7: png data does not decode",
        ),
        (
            lambda b: rewrite(b, meta={"num_steps": "101"}),
            "/camera/3rd_view: 100 messages, metadata says num_steps=101",
        ),
        (
            lambda b: rewrite(b, edit=lambda t, s, d: d[:-2] if t == "/proprio" else d),
            "/proprio: step 0: message is not valid JSON",
        ),
    ],
)
def test_bad_files_fail_with_one_clear_error(tmp_path, good_bytes, make_bad, fragment):
    bad = make_bad(good_bytes)
    path = tmp_path / "bad.mcap"
    path.write_bytes(bad)
    with pytest.raises(EpisodeError) as e:
        read_episode(path)
    msg = str(e.value)
    assert msg.startswith(f"{path}: ") and fragment in msg, msg


def test_missing_file():
    with pytest.raises(EpisodeError, match="nope.mcap: no such file"):
        read_episode("/nonexistent/nope.mcap")


def test_cli_validate_reports_each_file(tmp_path, capsys, episode, good_bytes):
    from stages import cli

    write_episode(tmp_path / "a.mcap", episode)
    (tmp_path / "b.mcap").write_bytes(good_bytes[:-100])
    assert cli.main(["episodes", "validate", str(tmp_path)]) == 1
    out = capsys.readouterr().out
    assert "ok       " in out and "a.mcap: 100 steps 64x64, task='stack_cube'" in out
    assert "INVALID  " in out and "b.mcap: truncated MCAP file" in out and "1 ok, 1 invalid" in out
    assert cli.main(["episodes", "validate", str(tmp_path / "a.mcap")]) == 0


def test_cli_validate_names_unreadable_paths_and_empty_directories(tmp_path, capsys):
    from stages import cli

    long_name = tmp_path / ("x" * 300 + ".mcap")  # longer than a file name may be (255 bytes)
    (tmp_path / "empty").mkdir()
    assert cli.main(["episodes", "validate", str(long_name), str(tmp_path / "empty")]) == 1
    lines = capsys.readouterr().out.strip().splitlines()
    assert lines[0].startswith(f"INVALID  {long_name}: ") and "name too long" in lines[0].lower(), lines[0]
    assert lines[1] == f"INVALID  {tmp_path / 'empty'}: a directory with no episode files (*.mcap) in it"
    assert lines[-1] == "0 ok, 2 invalid"
