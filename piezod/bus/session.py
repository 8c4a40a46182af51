"""Zenoh sessions as piezod opens them: peer mode on loopback, multicast scouting off — unless a
Zenoh config file says otherwise (routers, other hosts, TLS, ACL, user/password)."""

from __future__ import annotations

import json

import zenoh


def make_config(listen: list[str] | None = None, connect: list[str] | None = None,
                config_file: str | None = None) -> zenoh.Config:
    """A Zenoh config: from config_file when given (listen/connect then only fill gaps), else
    peer mode, multicast and gossip scouting off, the given endpoints."""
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
    return cfg


def open_session(listen=None, connect=None, config_file=None) -> zenoh.Session:
    return zenoh.open(make_config(listen, connect, config_file))
