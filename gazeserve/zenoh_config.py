"""zenoh session settings and the zenoh ``Config`` built from them.

zenoh's own defaults suit a LAN of peers, not a lab daemon: a default peer listens on every
interface, scouts by multicast and does not timestamp. gazeserve's default is an isolated session
that listens on loopback only, scouting off, timestamping on. ``deploy/zenoh/`` holds configs for a
lab peer and a router when several machines share a rig.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Literal

import zenoh
from pydantic import BaseModel, ConfigDict, Field

DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"


class ZenohSettings(BaseModel):
    """The ``[zenoh]`` table of a rig config."""

    model_config = ConfigDict(extra="forbid")

    mode: Literal["peer", "client", "router"] = "peer"
    #: Endpoints to listen on; a daemon's default is loopback only.
    listen: list[str] = Field(default_factory=lambda: [DEFAULT_ENDPOINT])
    #: Endpoints to connect to (a router, another peer).
    connect: list[str] = Field(default_factory=list)
    multicast_scouting: bool = False
    timestamping: bool = True
    #: A zenoh JSON5 config file loaded first; the fields above are applied over it.
    config_file: Path | None = None


def build_zenoh_config(s: ZenohSettings) -> zenoh.Config:
    """A zenoh ``Config`` from settings."""
    cfg = zenoh.Config.from_file(str(s.config_file)) if s.config_file else zenoh.Config()
    cfg.insert_json5("mode", json.dumps(s.mode))
    cfg.insert_json5("listen/endpoints", json.dumps(s.listen))
    cfg.insert_json5("connect/endpoints", json.dumps(s.connect))
    cfg.insert_json5("scouting/multicast/enabled", json.dumps(s.multicast_scouting))
    ts = {"router": s.timestamping, "peer": s.timestamping, "client": s.timestamping}
    cfg.insert_json5("timestamping/enabled", json.dumps(ts))
    return cfg


def client_settings(endpoint: str = DEFAULT_ENDPOINT) -> ZenohSettings:
    """Settings for a tool (``gazeserve echo``) that connects to a daemon and listens on nothing."""
    return ZenohSettings(mode="client", listen=[], connect=[endpoint])
