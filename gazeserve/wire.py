"""The wire format: msgpack of ``{"kind": …, "v": …, **model.model_dump()}``.

A client needs only ``msgpack`` to read a payload; the zenoh encoding of each sample is
``application/msgpack;gazeserve.<kind>/<v>`` so tools can tell the kind without decoding.
"""

from __future__ import annotations

from typing import Any, TypeVar

import msgpack
from pydantic import ValidationError

from gazeserve.messages import Message

M = TypeVar("M", bound=Message)

ENCODING_PREFIX = "application/msgpack"


class DecodeError(ValueError):
    """A payload that is not a valid message of the expected kind; the text says what was wrong."""


def encoding_for(cls: type[Message]) -> str:
    """The zenoh encoding string for a message class."""
    return f"{ENCODING_PREFIX};gazeserve.{cls.KIND}/{cls.VERSION}"


def encode(msg: Message) -> bytes:
    """Serialize a message to msgpack bytes."""
    data = msg.model_dump(mode="python")
    data["kind"] = msg.KIND
    data["v"] = msg.VERSION
    return msgpack.packb(data, use_bin_type=True)


def unpack(payload: bytes) -> dict[str, Any]:
    """Decode msgpack bytes into a map, or raise :class:`DecodeError`."""
    try:
        data = msgpack.unpackb(payload, raw=False, strict_map_key=True)
    except Exception as e:  # msgpack raises several unrelated types on garbage
        raise DecodeError(f"not msgpack ({type(e).__name__}: {e})") from None
    if not isinstance(data, dict):
        raise DecodeError(f"expected a msgpack map, got {type(data).__name__}")
    return data


def decode(payload: bytes, cls: type[M]) -> M:
    """Decode and validate a payload as ``cls``; raise :class:`DecodeError` naming what was wrong."""
    data = unpack(payload)
    kind = data.pop("kind", None)
    version = data.pop("v", None)
    if kind != cls.KIND:
        raise DecodeError(f"expected kind {cls.KIND!r}, got {kind!r}")
    if version != cls.VERSION:
        raise DecodeError(f"{cls.KIND}: expected schema version {cls.VERSION}, got {version!r}")
    try:
        return cls.model_validate(data)
    except ValidationError as e:
        first = e.errors()[0]
        loc = ".".join(str(p) for p in first["loc"]) or "<root>"
        raise DecodeError(f"{cls.KIND}: {loc}: {first['msg']} ({e.error_count()} error(s))") from None


def decode_any(payload: bytes) -> Message:
    """Decode a payload of any known kind (used by ``gazeserve echo``)."""
    from gazeserve.messages import message_types

    data = unpack(payload)
    cls = message_types().get(str(data.get("kind")))
    if cls is None:
        raise DecodeError(f"unknown kind {data.get('kind')!r}")
    return decode(payload, cls)
