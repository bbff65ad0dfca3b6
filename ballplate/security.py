"""Zenoh access control for the stack: identities, router ACL and TLS certificates, derived from the key table.

Every process authenticates to the router by **mutual TLS** (``transport/link/tls``, ``enable_mtls``): it
holds a certificate signed by the stack's own CA (:mod:`ballplate.pki`, ``ballplate secure init``) whose
common name is its node name (``robot``, ``servo``, ``high-level``, ``launcher``, ``faults``); the link is
encrypted and there is no password anywhere (the environment carries only the files' paths). The router's
``access_control`` block (zenoh 1.x format, subjects by ``cert_common_names``) is generated from
``ballplate_common.keys.ALL_KEYS``' ``publisher`` fields and :data:`CONSUMES`:

* default ``deny``: an unknown subject, or anything not listed below, is dropped by the router;
* **ingress** (what an identity may inject): ``put`` only on the keys it publishes, ``liveliness_token``
  only on its own tokens (``alive/<name>``, ``clock/participant/<name>/*`` for lockstep participants),
  ``declare_queryable`` / ``reply`` only on its own keys; everyone may declare subscribers and send queries
  inside the namespace (a declaration carries no data; what it may *receive* is the egress below);
* **egress** (what the router forwards to an identity): ``put`` / ``delete`` / ``reply`` only on the keys it
  consumes (:data:`CONSUMES`: the servo gets plate setpoints, joint states and ticks, never an image),
  liveliness tokens only of the keys it watches (and its own ``alive/<name>``, for its healthcheck);
  declarations and queries anywhere in the namespace (routing needs them; they carry no data of the bus).

So ``robot/joint_command`` is accepted only from ``servo``, ``servo/plate_setpoint`` only from
``high-level``, the clock only from ``robot``, nobody can register a fake lockstep participant or fake
another node's liveliness, and nobody reads what it does not need. A client without a certificate of the
stack's CA cannot open a session at all.

``write_secure_config(directory, ...)`` writes the certificates (:func:`ballplate.pki.init`: idempotent)
and ``router.json5`` (the router's full Zenoh configuration, for
``ballplate_runtime.bus.open_router(listen, config_file)``), and returns a :class:`SecureStack` whose
``env(name)`` gives the ``BALLPLATE_ZENOH_TLS_CA`` / ``_CERT`` / ``_KEY`` paths a process needs
(``BusConfig.from_env`` reads them).
"""
from __future__ import annotations

import json
import os
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterable, Mapping

from ballplate_common import keys as K

from . import pki

#: node name -> the ``KeySpec.publisher`` roles it holds besides ``any`` (which every identity holds).
DEFAULT_IDENTITIES: dict[str, tuple[str, ...]] = {
    "robot": ("robot",),
    "servo": ("servo", "participant"),
    "high-level": ("high-level", "participant"),
    "launcher": (),          # recorder / monitor: reads the bus, publishes only its own lifecycle/alive
    "faults": ("participant",),   # the fault injector: registers with the clock and acks, nothing else
    "recorder": (),          # bus.mcap across containers (ballplate.bus_record_service): reads, never writes
}

#: identities that hold only their listed roles, not ``any`` (no alive token, lifecycle or status of their own)
ONLY_LISTED_ROLES = frozenset({"faults"})

#: node name -> the keys (``KeySpec.name``) it receives: what the router forwards to it (egress). Every
#: subscription, liveliness watch and query of the processes is here (robot_process, servo, highlevel,
#: lockstep, launcher's monitor and recorder, ``ballplate status``, the fault injector); nothing else reaches them.
CONSUMES: dict[str, tuple[str, ...]] = {
    "robot": ("joint_command", "clock_ack", "clock_participant", "node_alive"),
    "servo": ("arm_description", "plate_setpoint", "joint_state", "clock_tick"),
    "high-level": ("arm_description", "stereo_images", "stereo_calibration", "joint_state", "servo_status",
                   "node_alive", "clock_tick"),
    # the launcher records the whole bus (bus.mcap, ballplate.bus_record) besides its monitor and recorder
    "launcher": tuple(k.name for k in K.ALL_KEYS),
    "faults": ("clock_tick", "clock_participant"),
    "recorder": tuple(k.name for k in K.ALL_KEYS),
}

#: message kinds every authenticated identity may send towards the router anywhere in the namespace
READ_MESSAGES = ("declare_subscriber", "declare_liveliness_subscriber", "query", "liveliness_query")
#: what the router may forward to every identity: declarations (routing and matching need them) and queries
#: (a query with a wildcard such as ``status/*`` must reach every queryable it matches; what a queryable answers
#: reaches the querier only through the querier's own egress ``reply`` rights)
DECLARATIONS = ("declare_subscriber", "declare_queryable", "declare_liveliness_subscriber", "liveliness_query",
                "query")
#: what carries data towards a consumer (egress), per consumed data key
DATA_MESSAGES = ("put", "delete", "reply")

#: where the compose deployment mounts the generated directory, as the containers see it
CONTAINER_SECURE_DIR = "/secure"

_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_-]*$")


@dataclass(frozen=True)
class Identity:
    """What one node may write: concrete key expressions (namespace included)."""

    name: str
    publishes: tuple[str, ...]     # put
    tokens: tuple[str, ...]        # liveliness tokens
    serves: tuple[str, ...]        # declare_queryable + reply (a publisher may also serve its own keys)


def identities(namespace: str = "ballplate",
               roles: Mapping[str, Iterable[str]] | None = None,
               key_specs: Iterable[K.KeySpec] = K.ALL_KEYS) -> dict[str, Identity]:
    """Derive every identity's write rights from the key table. ``roles`` maps node name -> publisher
    roles (default :data:`DEFAULT_IDENTITIES`); ``{node}`` in a pattern is the identity's own name."""
    roles = DEFAULT_IDENTITIES if roles is None else roles
    specs = tuple(key_specs)
    known_roles = {s.publisher for s in specs}
    out: dict[str, Identity] = {}
    for name, rs in roles.items():
        if not _NAME.match(name):
            raise ValueError(f"identity name {name!r}: letters, digits, '-' and '_' only")
        held = set(rs) if name in ONLY_LISTED_ROLES else set(rs) | {"any"}
        unknown = set(rs) - known_roles - {"any"}
        if unknown:
            raise ValueError(f"identity {name!r}: unknown publisher role(s) {sorted(unknown)}; "
                             f"the key table knows {sorted(known_roles)}")
        pubs, tokens = [], []
        for s in specs:
            if s.publisher not in held:
                continue
            key = s.owned(namespace, name)      # its own keys; an incarnation field is a wildcard
            (tokens if s.schema is None else pubs).append(key)
        out[name] = Identity(name, tuple(pubs), tuple(tokens), tuple(pubs))
    return out


def _rid(name: str, what: str) -> str:
    return f"{name}:{what}"


def consumed(name: str, namespace: str = "ballplate", consumes: Mapping[str, Iterable[str]] | None = None,
             key_specs: Iterable[K.KeySpec] = K.ALL_KEYS) -> tuple[list[str], list[str]]:
    """(data keys, liveliness keys) that identity ``name`` receives (wildcards), from :data:`CONSUMES`."""
    consumes = CONSUMES if consumes is None else consumes
    by_name = {s.name: s for s in key_specs}
    unknown = sorted(set(consumes.get(name, ())) - set(by_name))
    if unknown:
        raise ValueError(f"identity {name!r} consumes unknown key(s) {unknown}; the key table knows {sorted(by_name)}")
    data, tokens = [], []
    for k in consumes.get(name, ()):
        spec = by_name[k]
        (tokens if spec.schema is None else data).append(spec.wildcard(namespace))
    return data, tokens


def access_control(ids: Mapping[str, Identity], namespace: str = "ballplate",
                   consumes: Mapping[str, Iterable[str]] | None = None) -> dict:
    """The router's ``access_control`` block (zenoh 1.x: enabled, default_permission, rules, subjects,
    policies; subjects matched by the ``cert_common_names`` of their mutual-TLS certificates)."""
    everything = [f"{namespace}/**"]
    rules: list[dict] = [
        {"id": "bus:read", "permission": "allow", "flows": ["ingress"],
         "messages": list(READ_MESSAGES), "key_exprs": everything},
        {"id": "bus:declarations", "permission": "allow", "flows": ["egress"],
         "messages": list(DECLARATIONS), "key_exprs": everything},
    ]
    subjects: list[dict] = []
    policies: list[dict] = []
    for ident in ids.values():
        data, tokens = consumed(ident.name, namespace, consumes)
        own_alive = K.NODE_ALIVE.key(namespace, node=ident.name)
        mine: list[str] = ["bus:read", "bus:declarations"]
        for what, flow, messages, exprs in (
                ("publish", "ingress", ["put"], ident.publishes),
                ("tokens", "ingress", ["liveliness_token"], ident.tokens),
                ("serve", "ingress", ["declare_queryable", "reply"], ident.serves),
                ("receive", "egress", list(DATA_MESSAGES), data),
                ("watch", "egress", ["liveliness_token"], list(dict.fromkeys([*tokens, own_alive])))):
            if exprs:
                rules.append({"id": _rid(ident.name, what), "permission": "allow", "flows": [flow],
                              "messages": messages, "key_exprs": list(exprs)})
                mine.append(_rid(ident.name, what))
        subjects.append({"id": ident.name, "cert_common_names": [ident.name]})
        policies.append({"id": ident.name, "rules": mine, "subjects": [ident.name]})
    return {"enabled": True, "default_permission": "deny",
            "rules": rules, "subjects": subjects, "policies": policies}


def tls_block(cert_dir: str) -> dict:
    """The router's ``transport/link/tls``: its certificate, the CA its clients' certificates must chain to."""
    return {"root_ca_certificate": f"{cert_dir}/ca.pem", "listen_certificate": f"{cert_dir}/{pki.ROUTER}.pem",
            "listen_private_key": f"{cert_dir}/{pki.ROUTER}.key", "enable_mtls": True,
            # a link whose certificate expires is closed, not kept alive on the old handshake
            "close_link_on_expiration": True}


def router_config(ids: Mapping[str, Identity], cert_dir: str, namespace: str = "ballplate",
                  listen: Iterable[str] = ("tls/0.0.0.0:7447",),
                  consumes: Mapping[str, Iterable[str]] | None = None) -> dict:
    """A full Zenoh router configuration: router mode, TLS-only endpoints with mutual authentication, no
    multicast scouting, ACL. ``cert_dir``: the certificate directory as the router sees it."""
    listen = [e for e in listen]
    plain = [e for e in listen if not e.startswith("tls/")]
    if plain:
        raise ValueError(f"a secured router listens on tls/ endpoints only, not {', '.join(plain)}")
    return {
        "mode": "router",
        "listen": {"endpoints": listen},
        "scouting": {"multicast": {"enabled": False}},
        # no shared-memory shortcut: payloads (the images) cross the encrypted link like everything else, and
        # no segment in /dev/shm holds a stream that the ACL would keep from a local process of the same user
        "transport": {"link": {"tls": tls_block(cert_dir)}, "shared_memory": {"enabled": False}},
        "access_control": access_control(ids, namespace, consumes),
    }


def render_json5(config: dict, header: str = "") -> str:
    """JSON is valid JSON5; a comment header says where the file comes from."""
    lines = [f"// {line}".rstrip() for line in header.splitlines()] if header else []
    return "\n".join(lines + [json.dumps(config, indent=2)]) + "\n"


HEADER = ("Generated by ballplate.security from ballplate_common/keys.py: do not edit by hand.\n"
          "Regenerate: ballplate secure init DIR (certificates + this file); the template: "
          "python deploy/gen_credentials.py --template")

TLS_ENV = ("BALLPLATE_ZENOH_TLS_CA", "BALLPLATE_ZENOH_TLS_CERT", "BALLPLATE_ZENOH_TLS_KEY")


def tls_env(cert_dir: str, name: str) -> dict[str, str]:
    """The environment that points process ``name`` at its certificate (paths only: no secret in it)."""
    return dict(zip(TLS_ENV, (f"{cert_dir}/ca.pem", f"{cert_dir}/{name}.pem", f"{cert_dir}/{name}.key")))


@dataclass
class SecureStack:
    """A generated secure configuration on disk: certificates and the router's configuration."""

    directory: Path
    router_config_file: Path
    names: tuple[str, ...]
    pki: pki.Pki = field(repr=False)

    def env(self, name: str) -> dict[str, str]:
        """Environment variables for process ``name`` (``BusConfig.from_env`` reads them)."""
        if name not in self.names:
            raise KeyError(f"no identity {name!r}; known: {sorted(self.names)}")
        return tls_env(str(self.directory.resolve()), name)

    def tls(self, name: str) -> dict[str, str]:
        """``BusConfig`` fields (tls_ca, tls_cert, tls_key) for process ``name``."""
        e = self.env(name)
        return {"tls_ca": e[TLS_ENV[0]], "tls_cert": e[TLS_ENV[1]], "tls_key": e[TLS_ENV[2]]}


def write_secure_config(directory: str | os.PathLike, *, namespace: str = "ballplate",
                        listen: Iterable[str] = ("tls/0.0.0.0:7447",),
                        roles: Mapping[str, Iterable[str]] | None = None,
                        consumes: Mapping[str, Iterable[str]] | None = None,
                        cert_dir: str | None = None, router_hosts: Iterable[str] = (),
                        force: bool = False) -> SecureStack:
    """Write the certificates (CA, router, one per identity; 0600, kept if already there and valid: see
    :func:`ballplate.pki.init`) and ``router.json5`` into ``directory``.

    ``roles`` / ``consumes``: identities' write and read rights (default :data:`DEFAULT_IDENTITIES`,
    :data:`CONSUMES`). ``cert_dir``: the directory as the *router* sees it (e.g. ``/secure`` inside a container); default: the
    directory written here. ``router_hosts``: names clients dial the router by (certificate SANs)."""
    if isinstance(listen, str):
        listen = (listen,)
    d = Path(directory)
    ids = identities(namespace, roles)
    certs = pki.init(d, list(ids), router_hosts=router_hosts, namespace=namespace, force=force)
    cfg = router_config(ids, cert_dir or str(d.resolve()), namespace, listen, consumes)
    router = d / "router.json5"
    _write_private(router, render_json5(cfg, HEADER))
    return SecureStack(d, router, tuple(ids), certs)


def _write_private(path: Path, text: str) -> None:
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "w") as f:
        f.write(text)
    os.chmod(path, 0o600)
