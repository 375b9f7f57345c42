"""`vipra episodes validate`: square frames, channels that agree in time, non-regular files, --action-dim bounds."""

import io
import os
import threading

import numpy as np
import pytest
from episodes import make_episode
from mcap.reader import make_reader
from mcap.writer import Writer

from stages import cli
from vipra_jax.data import Episode, EpisodeError, EpisodeMeta, encode_episode, read_episode, write_episode
from vipra_jax.data.mcap_io import STEP_TIME_TOLERANCE, validate_episode

FPS = 5.0
STEP_NS = int(1e9 / FPS)


@pytest.fixture(scope="module")
def good(tmp_path_factory):
    path = tmp_path_factory.mktemp("eps") / "good.mcap"
    write_episode(path, make_episode(8, 32, seed=3))
    return path


def retimed(src: bytes, new_time) -> bytes:
    """A copy of an MCAP file with each message's log time `new_time(topic, sequence, log_time)`."""
    reader = make_reader(io.BytesIO(src))
    summary = reader.get_summary()
    out = io.BytesIO()
    w = Writer(out)
    w.start(profile="", library="test")
    chan = {}
    for cid, ch in summary.channels.items():
        schema = summary.schemas[ch.schema_id]
        chan[cid] = w.register_channel(
            ch.topic, ch.message_encoding, w.register_schema(schema.name, schema.encoding, schema.data)
        )
    for m in reader.iter_metadata():
        w.add_metadata(m.name, dict(m.metadata))
    for _, ch, msg in reader.iter_messages():
        t = new_time(ch.topic, msg.sequence, msg.log_time)
        w.add_message(chan[msg.channel_id], log_time=t, publish_time=t, data=msg.data, sequence=msg.sequence)
    w.finish()
    return out.getvalue()


def test_the_good_episode_passes_and_its_channels_agree(good, capsys):
    assert cli.main(["episodes", "validate", str(good)]) == 0
    assert "1 ok, 0 invalid" in capsys.readouterr().out
    assert STEP_TIME_TOLERANCE == 0.5


def test_swapped_camera_steps_are_refused(tmp_path, good):
    def swap_3_and_4(topic, seq, t):
        return {3: 4 * STEP_NS, 4: 3 * STEP_NS}.get(seq, t) if topic.startswith("/camera") else t

    bad = tmp_path / "swapped.mcap"
    bad.write_bytes(retimed(good.read_bytes(), swap_3_and_4))
    assert read_episode(bad).num_steps == 8  # plain reads trust the log times
    with pytest.raises(
        EpisodeError,
        match=r"swapped\.mcap: /camera/3rd_view: steps 3 and 4 in log-time order have "
        r"sequence numbers 4 and 3: the messages' log times are out of order",
    ):
        validate_episode(bad)


def test_swapped_camera_steps_without_sequences_are_caught_by_the_image_timestamps(tmp_path, good):
    src = retimed(good.read_bytes(), lambda topic, seq, t: t)
    reader = make_reader(io.BytesIO(src))
    summary = reader.get_summary()
    out = io.BytesIO()
    w = Writer(out)
    w.start(profile="", library="test")
    chan = {
        cid: w.register_channel(
            ch.topic,
            ch.message_encoding,
            w.register_schema(
                summary.schemas[ch.schema_id].name,
                summary.schemas[ch.schema_id].encoding,
                summary.schemas[ch.schema_id].data,
            ),
        )
        for cid, ch in summary.channels.items()
    }
    for m in reader.iter_metadata():
        w.add_metadata(m.name, dict(m.metadata))
    for _, ch, msg in reader.iter_messages():
        t = (
            {3: 4 * STEP_NS, 4: 3 * STEP_NS}.get(msg.sequence, msg.log_time)
            if ch.topic.startswith("/cam")
            else msg.log_time
        )
        w.add_message(chan[msg.channel_id], log_time=t, publish_time=t, data=msg.data, sequence=0)
    w.finish()
    bad = tmp_path / "noseq.mcap"
    bad.write_bytes(out.getvalue())
    with pytest.raises(
        EpisodeError,
        match=r"/camera/3rd_view: step 3: the image's timestamp 0\.800000 s is not its "
        r"log time 0\.600000 s",
    ):
        validate_episode(bad)


@pytest.mark.parametrize(("late_ns", "ok"), [(10**9, False), (STEP_NS // 2 + 1, False), (STEP_NS // 2, True)])
def test_actions_stamped_late_are_refused_beyond_half_a_step(tmp_path, good, capsys, late_ns, ok):
    bad = tmp_path / "late.mcap"
    bad.write_bytes(retimed(good.read_bytes(), lambda topic, seq, t: t + late_ns if topic == "/action" else t))
    assert cli.main(["episodes", "validate", str(bad)]) == (0 if ok else 1)
    out = capsys.readouterr().out
    if not ok:
        want = (
            f"INVALID  {bad}: /action: step 0 is logged at {late_ns / 1e9:.6f} s, its camera frame at 0.000000 s: "
            "more than 0.5 of a step (1/5 s) apart; every channel needs one log time per step"
        )
        assert want in out


def test_non_square_frames_are_refused(tmp_path):
    e = make_episode(4, 32, seed=0)
    wide = np.concatenate([e.frames, e.frames[:, :, :16]], axis=2)  # 48 wide, 32 high
    path = write_episode(tmp_path / "wide.mcap", Episode(wide, e.actions, e.proprio, e.meta))
    assert read_episode(path).image_hw == (32, 48)
    with pytest.raises(
        EpisodeError,
        match=r"wide\.mcap: metadata 'vipra\.episode': frames are 48x32 \(WxH\); the "
        r"format's frames are square",
    ):
        validate_episode(path)


def test_dev_zero_and_a_fifo_are_refused_at_once(tmp_path, capsys):
    fifo = tmp_path / "pipe.mcap"
    os.mkfifo(fifo)
    done = []
    worker = threading.Thread(target=lambda: done.append(cli.main(["episodes", "validate", "/dev/zero", str(fifo)])))
    worker.start()
    worker.join(20)
    assert not worker.is_alive(), "validate hung on a device or FIFO"
    assert done == [1]
    lines = capsys.readouterr().out.strip().splitlines()
    assert (
        lines[0] == "INVALID  /dev/zero: not a regular file (a directory, device or FIFO); an episode is an .mcap file"
    )
    assert lines[1] == f"INVALID  {fifo}: not a regular file (a directory, device or FIFO); an episode is an .mcap file"
    assert lines[-1] == "0 ok, 2 invalid"


@pytest.mark.parametrize("dim", ["-1", "65", "seven"])
def test_an_impossible_action_dim_is_refused(good, capsys, dim):
    with pytest.raises(SystemExit) as e:
        cli.main(["episodes", "validate", str(good), "--action-dim", dim])
    assert e.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()[-1]
    assert "argument --action-dim: expected" in err and "0" in err and "64" in err


def test_action_dim_0_accepts_any_and_7_is_checked(tmp_path, capsys):
    e = make_episode(4, 32, seed=0)
    six = Episode(e.frames, e.actions[:, :6].copy(), e.proprio, e.meta)
    path = write_episode(tmp_path / "six.mcap", six)
    assert cli.main(["episodes", "validate", str(path), "--action-dim", "0"]) == 0
    assert cli.main(["episodes", "validate", str(path)]) == 1
    assert "field 'action_dim': 6, expected 7" in capsys.readouterr().out


def test_an_actionless_square_episode_still_passes(tmp_path):
    e = make_episode(5, 32, seed=1, actions=False, proprio_dim=0)
    meta = EpisodeMeta("t", "do it", "human_proxy", FPS, 0, None)
    path = write_episode(tmp_path / "v.mcap", Episode(e.frames, None, None, meta))
    assert validate_episode(path).actions is None and encode_episode(read_episode(path)) == path.read_bytes()
