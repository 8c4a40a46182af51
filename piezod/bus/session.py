"""Zenoh sessions as piezod opens them: peer mode on loopback, multicast scouting off — unless a
Zenoh config file says otherwise (routers, other hosts, TLS, ACL, user/password)."""

from __future__ import annotations

import json

import zenoh


def make_config(listen: list[str] | None = None, connect: list[str] | None = None,
                config_file: str | None = None, max_message_bytes: int | None = None) -> zenoh.Config:
    """A Zenoh config: from config_file when given (listen/connect then only fill gaps), else
    peer mode, multicast and gossip scouting off, the given endpoints. max_message_bytes: the
    largest message the transport takes in (Zenoh's default is 1 GiB), unless the file sets it."""
    if config_file:
        cfg = zenoh.Config.from_file(config_file)
    else:
        cfg = zenoh.Config()
        cfg.insert_json5("mode", json.dumps("peer"))
        cfg.insert_json5("scouting/multicast/enabled", "false")
        cfg.insert_json5("scouting/gossip/enabled", "false")
        if listen:
            cfg.insert_json5("listen/endpoints", json.dumps(list(listen)))
        if connect:
            cfg.insert_json5("connect/endpoints", json.dumps(list(connect)))
    if max_message_bytes is not None:
        current = json.loads(cfg.get_json("transport/link/rx/max_message_size"))
        if not config_file or current == ZENOH_DEFAULT_MAX_MESSAGE:
            cfg.insert_json5("transport/link/rx/max_message_size", str(int(max_message_bytes)))
    return cfg


ZENOH_DEFAULT_MAX_MESSAGE = 1 << 30


def open_session(listen=None, connect=None, config_file=None, max_message_bytes=None) -> zenoh.Session:
    return zenoh.open(make_config(listen, connect, config_file, max_message_bytes))
