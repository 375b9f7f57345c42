"""The episode format as a versioned JSON Schema, shipped in the package (`episode.schema.json`).

One document describes an episode file's parts: the metadata record `vipra.episode` (MCAP metadata values are
strings: strings as they are, everything else as its JSON text), and the JSON message of each channel. It is
generated from the constants the reader and writer use (`episode_json_schema()`), a test keeps the shipped file
equal to it, and `vipra episodes validate` checks metadata records and JSON messages with it (`jsonschema`), so a
writer in another language can validate against the same file. The rules no JSON Schema can state (message
counts, log-time order, image bytes that decode to the declared size, finite vectors of the declared length) are
`read_episode`'s; docs/data_format.md lists both.
"""

from __future__ import annotations

import json
from functools import cache
from pathlib import Path
from typing import Any

from vipra_jax.data.episode import (
    ACTION_JSON_SCHEMA,
    ACTION_TOPIC,
    IMAGE_JSON_SCHEMA,
    META_TYPES,
    METADATA_NAME,
    NULLABLE_META,
    PROPRIO_JSON_SCHEMA,
    PROPRIO_TOPIC,
    SCHEMA_VERSION,
    EpisodeError,
)

SCHEMA_PATH = Path(__file__).with_name("episode.schema.json")
SCHEMA_ID = f"https://github.com/vipra-jax/vipra-jax/episode/v{SCHEMA_VERSION}.schema.json"

_INT = r"^(0|[1-9][0-9]*)$"
_NUMBER = r"^-?(0|[1-9][0-9]*)(\.[0-9]+)?([eE][-+]?[0-9]+)?$"
_SIZES = {
    "num_steps": ("number of control steps T (messages per channel)", r"^[1-9][0-9]*$"),
    "image_height": ("H, pixels", r"^[1-9][0-9]*$"),
    "image_width": ("W, pixels", r"^[1-9][0-9]*$"),
    "action_dim": ("A: numbers per /action message; 0 = no /action channel (actionless video)", _INT),
    "proprio_dim": ("P: numbers per /proprio message; 0 = no /proprio channel", _INT),
}
_META_DOC = {
    "task": "task name (e.g. put_carrot_on_plate, play, lerobot:<dataset>)",
    "instruction": "the language instruction ('' for play)",
    "embodiment": "what recorded it (widowx250s, floating_hand, human, a LeRobot robot_type)",
    "fps": "control rate in Hz, a JSON number > 0 (5.0 in this project's data)",
    "seed": "the seed the episode was generated with (0 for ingested data), a JSON integer",
    "success": "whether the task succeeded at the last step; null when not known",
    "camera": "camera name; the image channel is /camera/<camera>",
}


def _meta_property(key: str, tp: type) -> dict[str, Any]:
    doc = _META_DOC[key]
    if key in NULLABLE_META and tp is bool:
        return {"enum": ["true", "false", "null"], "description": doc}
    if tp is bool:
        return {"enum": ["true", "false"], "description": doc}
    if tp is int:
        return {"type": "string", "pattern": r"^-?(0|[1-9][0-9]*)$", "description": doc}
    if tp is float:
        return {"type": "string", "pattern": _NUMBER, "description": doc}
    if key == "camera":
        return {"type": "string", "pattern": r"^[^/]+$", "description": doc}
    return {"type": "string", "description": doc}


def episode_json_schema() -> dict[str, Any]:
    """The schema document (draft 2020-12): `$defs` holds `metadata` and the message schemas; `channels` says
    which topic carries which message and when it is present."""
    meta_props: dict[str, Any] = {"schema_version": {"const": str(SCHEMA_VERSION), "description": "format version"}}
    meta_props.update({k: _meta_property(k, t) for k, t in META_TYPES.items()})
    meta_props.update({k: {"type": "string", "pattern": p, "description": d} for k, (d, p) in _SIZES.items()})
    return {
        "$schema": "https://json-schema.org/draft/2020-12/schema",
        "$id": SCHEMA_ID,
        "title": f"vipra-jax episode, format version {SCHEMA_VERSION}",
        "description": (
            "One MCAP file per episode. The metadata record named "
            f"{METADATA_NAME!r} (string values) is $defs/metadata; the messages of each channel are JSON "
            "(except camera channels, which may also be protobuf foxglove.CompressedImage/RawImage); step t of a "
            "channel is its t-th message in log-time order."
        ),
        "$defs": {
            "metadata": {
                "type": "object",
                "required": sorted(meta_props),
                "properties": meta_props,
                "additionalProperties": {"type": "string"},
            },
            "image": IMAGE_JSON_SCHEMA | {"required": ["format", "data"]},
            "action": ACTION_JSON_SCHEMA | {"required": ["action"]},
            "proprio": PROPRIO_JSON_SCHEMA | {"required": ["state"]},
        },
        "channels": {
            "/camera/<camera>": {"message": "#/$defs/image", "present": "always"},
            ACTION_TOPIC: {"message": "#/$defs/action", "present": "when action_dim > 0"},
            PROPRIO_TOPIC: {"message": "#/$defs/proprio", "present": "when proprio_dim > 0"},
        },
    }


@cache
def _validators() -> dict[str, Any]:
    import jsonschema  # noqa: PLC0415 (only validation needs it)

    doc = json.loads(SCHEMA_PATH.read_text())
    cls = jsonschema.validators.validator_for(doc)
    return {part: cls({**doc["$defs"][part], "$defs": doc["$defs"]}) for part in doc["$defs"]}


def check_against_schema(where: str, part: str, value: Any) -> None:
    """Raise `EpisodeError` naming the first field of `value` that `$defs/<part>` of the shipped schema refuses."""
    errors = sorted(_validators()[part].iter_errors(value), key=lambda e: list(e.absolute_path))
    if errors:
        e = errors[0]
        field = ".".join(str(p) for p in e.absolute_path)
        if e.validator == "required":
            raise EpisodeError(f"{where}: {e.message} (schema $defs/{part})")
        raise EpisodeError(f"{where}: field {field!r}: {e.message} (schema $defs/{part})")
