"""``ballplate service router``: a standalone Zenoh router (zenoh-python in router mode; there is no zenohd on
PyPI or in Debian), for deployments where the router is its own process or container. ``ballplate run``
opens its router in-process instead (:func:`ballplate.launcher.Stack`)."""
from __future__ import annotations

import json
import logging
import os
import threading
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from ballplate_common import keys
from ballplate_common.config import ConfigError, config_from_dict
from ballplate_runtime.bus import ROUTER_LEASE, DEFAULT_ENDPOINT, open_router, setup_logging, stop_on_signals

log = logging.getLogger("ballplate.router")
CLOSE_TIMEOUT = 10.0   # s the Zenoh session may take to close on SIGTERM before the process exits without it


@dataclass(frozen=True)
class RouterConfig:
    """``listen``: endpoints to listen on. ``zenoh_config``: a JSON5 zenoh config file (access control,
    TLS, user/password auth); ``listen`` is applied on top of it when given."""

    listen: list[str] = field(default_factory=lambda: ["tcp/0.0.0.0:7447"])
    zenoh_config: str | None = None
    lease: float = ROUTER_LEASE   # s: its clients notice a silent router within it

    def __post_init__(self) -> None:
        if not all("/" in e for e in self.listen):
            raise ConfigError(f"listen must be a list of endpoints like {DEFAULT_ENDPOINT!r}")
        if not 0.05 <= self.lease <= 60:
            raise ConfigError(f"lease must be a number of seconds in [0.05, 60], got {self.lease!r}")

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "RouterConfig":
        """The one loader (ballplate_common.config): types checked, unknown keys refused, one line."""
        return config_from_dict(cls, d, "router config")

    @classmethod
    def load(cls, path: str | Path) -> "RouterConfig":
        return cls.from_dict(json.loads(Path(path).read_text()))


def _refuse_plain_beside_mtls(cfg: RouterConfig) -> None:
    """A config file with mutual TLS describes a secured router: a plain tcp/ endpoint beside it would accept
    sessions without any certificate (ConfigError, one line)."""
    if not cfg.zenoh_config:
        return
    import zenoh

    try:
        zc = zenoh.Config.from_file(cfg.zenoh_config)
    except zenoh.ZError as exc:
        raise ConfigError(f"router config: zenoh_config {cfg.zenoh_config}: {str(exc).splitlines()[0]}") from None
    if json.loads(zc.get_json("transport/link/tls/enable_mtls")) is not True:
        return
    listen = cfg.listen or json.loads(zc.get_json("listen/endpoints")) or []
    if isinstance(listen, dict):        # zenoh's per-mode form {router: [...], peer: [...]}
        listen = listen.get("router", [])
    plain = [e for e in listen if not str(e).startswith("tls/")]
    if plain:
        raise ConfigError(f"router config: {cfg.zenoh_config} requires mutual TLS, but listen has the plain "
                          f"endpoint {plain[0]} (use tls/...)")


Config = RouterConfig   # the entry shape of every process (ballplate service): Config.from_dict, then run


def main(config_path: str | Path) -> int:
    """``ballplate service router --config FILE`` without the CLI: load the JSON config, run."""
    return run(Config.load(config_path))


def run(cfg: RouterConfig) -> int:
    """Open the router, serve until SIGINT/SIGTERM, close it."""
    setup_logging("router")
    _refuse_plain_beside_mtls(cfg)
    stop = stop_on_signals()
    session = open_router(cfg.listen, cfg.zenoh_config, lease=cfg.lease)
    # alive/router: the launcher waits for every process's token, the router's included
    ns = os.environ.get("BALLPLATE_NAMESPACE", "ballplate")
    token = session.liveliness().declare_token(keys.NODE_ALIVE.key(ns, node="router"))
    log.info("router listening on %s", ", ".join(cfg.listen) or "(config file endpoints)")
    try:
        while not stop.wait(0.5):
            pass
    finally:
        # A router asked to stop must stop (compose, the launcher and a lab's service manager all wait on it):
        # closing the Zenoh session is bounded, and a close that hangs is logged and the process exits anyway.
        def close() -> None:
            token.undeclare()
            session.close()
        closer = threading.Thread(target=close, name="router-close", daemon=True)
        closer.start()
        closer.join(CLOSE_TIMEOUT)
        if closer.is_alive():
            log.warning("router: the Zenoh session did not close within %.0f s; exiting without it", CLOSE_TIMEOUT)
            logging.shutdown()
            os._exit(0)
        log.info("router closed")
    return 0
