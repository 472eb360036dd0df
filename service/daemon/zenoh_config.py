"""Zenoh session configuration: a listening peer or a connecting client on loopback by default,
multicast scouting off.

``LOWFC_ZENOH_LISTEN`` / ``LOWFC_ZENOH_CONNECT`` (comma-separated endpoints) or a json5 config
file point a session elsewhere (routers in production); explicit endpoints always win over
scouting, so a session never wanders onto another network.
"""

from __future__ import annotations

import json

import zenoh

__all__ = ["DEFAULT_ENDPOINT", "make_config", "router_config", "key", "close_session", "declare_loop_publisher"]

DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"


def make_config(listen: list[str] | None = None, connect: list[str] | None = None, mode: str | None = None,
                config_file: str | None = None) -> "zenoh.Config":
    """A session's configuration. ``mode`` None: the config file's mode if a file is given; otherwise
    ``client`` for a session that only connects (a router or a listening peer routes for it: two
    connect-only peers behind a router would not reach each other) and ``peer`` for one that listens.
    Endpoints given replace the file's (``listen=[]``: the session does not listen); over a file an
    empty ``connect`` keeps the file's (an unset ``LOWFC_ZENOH_CONNECT`` leaves a session file's router
    in place)."""
    conf = zenoh.Config.from_file(config_file) if config_file else zenoh.Config()
    if mode is None and not config_file:
        mode = "client" if not listen and connect else "peer"
    if mode is not None:
        conf.insert_json5("mode", json.dumps(mode))
    if listen is not None:
        conf.insert_json5("listen/endpoints", json.dumps(list(listen)))
    if connect is not None and (connect or not config_file):
        conf.insert_json5("connect/endpoints", json.dumps(list(connect)))
    conf.insert_json5("scouting/multicast/enabled", "false")
    return conf


def router_config(config_file: str, listen: list[str] | None = None) -> "zenoh.Config":
    """A router's configuration from its json5 file (``deploy/zenoh/router.json5``), its listen endpoints
    optionally replaced; the file must say ``mode: "router"``."""
    conf = zenoh.Config.from_file(config_file)
    if json.loads(conf.get_json("mode")) != "router":
        raise ValueError(f"{config_file} is not a router configuration (mode {conf.get_json('mode')})")
    if listen is not None:
        conf.insert_json5("listen/endpoints", json.dumps(list(listen)))
    return conf


def key(instrument: str, suffix: str) -> str:
    """The key expression ``lowfc/<instrument>/<suffix>``."""
    if not instrument or "/" in instrument or "*" in instrument:
        raise ValueError(f"instrument name {instrument!r} must be a single key chunk (no '/', no '*')")
    return f"lowfc/{instrument}/{suffix}"


def close_session(session, entities) -> None:
    """Undeclare publishers, subscribers, queryables and tokens, then close the session.

    Every Zenoh session lowfc opens ends here: a callback subscriber left declared keeps the
    interpreter from exiting. Entities already gone with the session are skipped.
    """
    if session is None:
        return
    for ent in entities:
        try:
            ent.undeclare()
        except Exception:  # already undeclared, or gone with the session
            pass
    session.close()


def declare_loop_publisher(session, key_expr: str, *, block: bool = True):
    """A publisher on the loop's critical path (camera frames, DM commands).

    Express (sent at once, never batched with other messages) at real-time priority, reliable;
    ``block`` chooses congestion control BLOCK (DM commands: never lost) or DROP (camera frames:
    a frame that cannot leave is stale anyway, and the daemon keeps only the newest).
    """
    import zenoh

    return session.declare_publisher(
        key_expr, express=True, priority=zenoh.Priority.REAL_TIME, reliability=zenoh.Reliability.RELIABLE,
        congestion_control=zenoh.CongestionControl.BLOCK if block else zenoh.CongestionControl.DROP)
