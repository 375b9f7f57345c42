"""Episodes as real writers write them: the Foxglove SDK (sequence numbers from 1, JSON or its native protobuf
CompressedImage and RawImage channels) and messages out of order; steps come from log time, not sequence."""

import base64
import io
import json

import foxglove
import numpy as np
import pytest
from episodes import make_episode
from foxglove.channels import CompressedImageChannel, RawImageChannel
from foxglove.messages import CompressedImage, RawImage, Timestamp
from mcap.reader import make_reader
from mcap.writer import Writer

from vipra_jax.data import EpisodeError, encode_episode, read_episode
from vipra_jax.data.episode import ACTION_JSON_SCHEMA, IMAGE_JSON_SCHEMA, METADATA_NAME, PROPRIO_JSON_SCHEMA
from vipra_jax.data.mcap_io import _meta_record, encode_png, read_frames


@pytest.fixture(scope="module")
def episode():
    return make_episode(num_steps=16, size=32, seed=3)


def write_with_foxglove_sdk(path, ep, image: str) -> None:
    """The episode through the Foxglove SDK: image 'json' (our documented layout), 'protobuf' or 'raw'."""
    ctx = foxglove.Context()
    with foxglove.open_mcap(path, context=ctx) as mcap:
        mcap.write_metadata(METADATA_NAME, _meta_record(ep))
        topic = f"/camera/{ep.meta.camera}"
        if image == "json":
            cam = foxglove.Channel(topic, schema=IMAGE_JSON_SCHEMA, context=ctx)
        elif image == "protobuf":
            cam = CompressedImageChannel(topic, context=ctx)
        else:
            cam = RawImageChannel(topic, context=ctx)
        act = foxglove.Channel("/action", schema=ACTION_JSON_SCHEMA, context=ctx)
        prop = foxglove.Channel("/proprio", schema=PROPRIO_JSON_SCHEMA, context=ctx)
        for t in range(ep.num_steps):
            ns = 1_700_000_000_000_000_000 + t * 200_000_000  # wall-clock log times, 5 Hz
            stamp = Timestamp(sec=ns // 10**9, nsec=ns % 10**9)
            png = encode_png(ep.frames[t])
            if image == "json":
                cam.log({"format": "png", "data": base64.b64encode(png).decode(), "frame_id": "cam"}, log_time=ns)
            elif image == "protobuf":
                cam.log(CompressedImage(timestamp=stamp, frame_id="cam", data=png, format="png"), log_time=ns)
            else:
                h, w, _ = ep.frames[t].shape
                raw = ep.frames[t][..., ::-1].tobytes()  # bgr8, as OpenCV cameras give it
                cam.log(
                    RawImage(timestamp=stamp, width=w, height=h, encoding="bgr8", step=3 * w, data=raw), log_time=ns
                )
            act.log({"action": [float(x) for x in ep.actions[t]]}, log_time=ns)
            prop.log({"state": [float(x) for x in ep.proprio[t]]}, log_time=ns)


@pytest.mark.parametrize("image", ["json", "protobuf", "raw"])
def test_foxglove_sdk_episodes_read_exactly(tmp_path, episode, image):
    path = tmp_path / f"{image}.mcap"
    write_with_foxglove_sdk(path, episode, image)
    with open(path, "rb") as f:  # really the SDK's numbering: sequences start at 1
        seqs = [m.sequence for _, ch, m in make_reader(f).iter_messages() if ch.topic == "/action"]
    assert seqs[0] == 1
    back = read_episode(path)
    np.testing.assert_array_equal(back.frames, episode.frames)
    np.testing.assert_array_equal(back.actions, episode.actions)
    np.testing.assert_array_equal(back.proprio, episode.proprio)
    assert back.meta == episode.meta
    np.testing.assert_array_equal(read_frames(path, [5, 0, 15]), episode.frames[[5, 0, 15]])


def _reorder(data: bytes, key=None, edit=None) -> bytes:
    """The same file with its messages written in another order (and sequence numbers dropped), or edited."""
    reader = make_reader(io.BytesIO(data))
    summary = reader.get_summary()
    out = io.BytesIO()
    w = Writer(out)
    w.start(profile="", library="test")
    chan = {
        cid: w.register_channel(
            ch.topic,
            ch.message_encoding,
            w.register_schema(summary.schemas[ch.schema_id].name, "jsonschema", summary.schemas[ch.schema_id].data),
        )
        for cid, ch in summary.channels.items()
    }
    for m in reader.iter_metadata():
        w.add_metadata(m.name, dict(m.metadata))
    msgs = [(ch.topic, m) for _, ch, m in reader.iter_messages()]
    for topic, m in sorted(msgs, key=key) if key else msgs:
        log_time, payload = edit(topic, m) if edit else (m.log_time, m.data)
        w.add_message(chan[m.channel_id], log_time=log_time, publish_time=log_time, data=payload, sequence=0)
    w.finish()
    return out.getvalue()


def test_messages_written_out_of_order_are_put_in_log_time_order(tmp_path, episode):
    reversed_file = _reorder(encode_episode(episode), key=lambda tm: -tm[1].log_time)
    path = tmp_path / "reversed.mcap"
    path.write_bytes(reversed_file)
    back = read_episode(path)
    np.testing.assert_array_equal(back.frames, episode.frames)
    np.testing.assert_array_equal(back.actions, episode.actions)


def test_ambiguous_order_is_refused(tmp_path, episode):
    good = encode_episode(episode)
    same_time = _reorder(good, edit=lambda t, m: (0 if t == "/action" else m.log_time, m.data))
    path = tmp_path / "same.mcap"
    path.write_bytes(same_time)
    with pytest.raises(EpisodeError, match=r"/action: two messages at log time 0 ns"):
        read_episode(path)

    def wrong_step(topic, m):
        msg = json.loads(m.data)
        if topic == "/action" and msg["step"] == 3:
            msg["step"] = 4
        return m.log_time, json.dumps(msg).encode()

    path.write_bytes(_reorder(good, edit=wrong_step))
    with pytest.raises(EpisodeError, match=r"/action: the message at log-time position 3 says step 4"):
        read_episode(path)
