"""The episode format as a shipped JSON Schema: generated from the code, used by `vipra episodes validate`, and
usable by another writer with a plain `jsonschema` validator."""

import contextlib
import dataclasses
import io
import json

import jsonschema
import numpy as np
import pytest
from episodes import make_episode
from test_mcap import rewrite

from stages import cli
from vipra_jax.data import Episode, encode_episode, write_episode
from vipra_jax.data.episode_schema import SCHEMA_PATH, episode_json_schema
from vipra_jax.data.mcap_io import _meta_record


def test_the_shipped_schema_is_the_generated_one_and_a_valid_json_schema():
    shipped = json.loads(SCHEMA_PATH.read_text())
    assert shipped == json.loads(json.dumps(episode_json_schema()))  # regenerate: see episode_schema.py
    jsonschema.Draft202012Validator.check_schema(shipped)


def test_a_plain_jsonschema_validator_accepts_what_the_writer_writes():
    doc = json.loads(SCHEMA_PATH.read_text())
    meta = {**doc["$defs"]["metadata"], "$defs": doc["$defs"]}
    for ep in (make_episode(5, 16, seed=0), make_episode(5, 16, seed=1, actions=False, proprio_dim=0)):
        jsonschema.validate(_meta_record(ep), meta)
    unknown = dataclasses.replace(make_episode(5, 16).meta, success=None)
    assert _meta_record(Episode(make_episode(5, 16).frames, None, None, unknown))["success"] == "null"
    jsonschema.validate(_meta_record(Episode(make_episode(5, 16).frames, None, None, unknown)), meta)
    with pytest.raises(jsonschema.ValidationError, match="'True' is not one of"):
        jsonschema.validate({**_meta_record(make_episode(5, 16)), "success": "True"}, meta)
    action = {**doc["$defs"]["action"], "$defs": doc["$defs"]}
    jsonschema.validate({"step": 0, "action": [0.0] * 7}, action)
    with pytest.raises(jsonschema.ValidationError):
        jsonschema.validate({"step": 0, "action": "0,0,0"}, action)


def _validate(tmp_path, data: bytes, *extra) -> tuple[int, str]:
    """`vipra episodes validate` on these bytes: (exit code, what it printed)."""
    path = tmp_path / "ep.mcap"
    path.write_bytes(data)
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        rc = cli.main(["episodes", "validate", str(path), *extra])
    return rc, buf.getvalue()


@pytest.mark.parametrize(
    "edit,fragment",
    [
        ({"num_steps": "20.0"}, "field 'num_steps': '20.0' does not match"),
        ({"camera": None}, "metadata 'vipra.episode': missing field 'camera'"),
        ({"fps": "5 Hz"}, "field 'fps': expected float"),  # the reader's own check comes first
        ({"success": "yes"}, "field 'success': expected bool"),
    ],
)
def test_validate_names_the_metadata_field_the_format_refuses(tmp_path, edit, fragment):
    rc, out = _validate(tmp_path, rewrite(encode_episode(make_episode(20, 16)), meta=edit))
    assert rc == 1 and out.startswith("INVALID") and fragment in out, out


def test_validate_checks_every_json_message_and_the_action_dimension(tmp_path):
    good = encode_episode(make_episode(20, 16))
    assert _validate(tmp_path, good)[0] == 0

    def bad_action(topic, seq, data):
        if topic != "/action" or seq != 4:
            return data
        return json.dumps({"step": 4, "action": "0,0,0,0,0,0,1"}).encode()

    rc, out = _validate(tmp_path, rewrite(good, edit=bad_action))
    assert rc == 1 and "/action: message 4 in log-time order: field 'action': '0,0,0,0,0,0,1' is not of type" in out

    six = make_episode(20, 16)
    six = Episode(six.frames, np.ascontiguousarray(six.actions[:, :6]), six.proprio, six.meta)
    path = write_episode(tmp_path / "six.mcap", six)
    rc, out = _validate(tmp_path, path.read_bytes())
    assert rc == 1 and "field 'action_dim': 6, expected 7" in out
    assert _validate(tmp_path, path.read_bytes(), "--action-dim", "0")[0] == 0
    assert _validate(tmp_path, path.read_bytes(), "--action-dim", "6")[0] == 0
