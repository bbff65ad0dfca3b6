"""The compose deployment from the installed package: ``ballplate deploy init DIR`` and ``ballplate deploy health``.

``init`` writes everything ``docker compose`` needs into one directory, from the templates shipped as package
data (``ballplate/deploy_templates/``: the repository's ``deploy/`` files, kept identical by a test):

    DIR/docker-compose.yml, DIR/router.json5, DIR/secure/docker-compose.secure.yml   the compose files
    DIR/run/config/{router,robot,servo,high-level,recorder}.json, DIR/run/run.json  the process configs
    DIR/secure/generated/ (--secure)     router.json5 (mutual TLS + access control), the CA and one
                                         certificate + key per identity (``ballplate secure init``, 0600)
    DIR/.env                             COMPOSE_FILE, BALLPLATE_RUN_DIR, ... (compose reads it by itself)

so that ``cd DIR && docker compose up`` runs the stack. The process configs are the launcher's
(``RunConfig.process_configs``) with the container paths, plus the high level's standalone end
(:func:`container_configs`); the certificates come from :mod:`ballplate.security` (no password anywhere).

``health NAME`` is the containers' healthcheck: exit 0 iff node NAME holds its liveliness token on the bus
(a probe session of its own, which declares nothing, so it cannot vouch for itself).
"""
from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

CONTAINER_RUN_DIR = "/run-dir"
CONTAINER_ROUTER_CONFIG = "/etc/ballplate/router.json5"
PROCESSES = ("router", "robot", "servo", "high-level", "recorder")
CONTAINER_UID = 10001            # the image's user (deploy/Dockerfile): it writes the run directory

#: package template -> where it goes in DIR (the layout of the repository's deploy/ directory)
TEMPLATES = {
    "docker-compose.yml": "docker-compose.yml",
    "router.json5": "router.json5",
    "docker-compose.secure.yml": "secure/docker-compose.secure.yml",
}


class DeployError(ValueError):
    """A deployment that cannot be written as asked (a user error: one line)."""


def container_configs(cfg, secure: bool = False) -> dict[str, dict[str, Any]]:
    """Each container's process config for ``cfg`` (a RunConfig), with container paths (``secure``: the
    router listens on TLS only)."""
    if not cfg.end_on_done:
        raise DeployError(f"scenario {cfg.scenario}: runs a fixed duration; across containers only scenarios that "
                          "end when the high level is done are supported (its exit ends the compose run)")
    if cfg.faults:
        raise DeployError("fault injection needs the launcher; not supported across containers")
    out = {"router": {"listen": [f"{'tls' if secure else 'tcp'}/0.0.0.0:7447"], "zenoh_config": CONTAINER_ROUTER_CONFIG}}
    out.update(cfg.process_configs(CONTAINER_RUN_DIR))
    out["high-level"] = {**out["high-level"], "exit_when_done": True, "max_duration": float(cfg.duration)}
    out["recorder"] = {"run_dir": CONTAINER_RUN_DIR, "clock": cfg.clock}   # bus.mcap (no launcher here)
    return out


def write_configs(run_dir: str | Path, cfg, secure: bool = False) -> dict[str, Path]:
    """Write the process configs and run.json into ``run_dir``; returns {process: file}."""
    run_dir = Path(run_dir).resolve()
    (run_dir / "config").mkdir(parents=True, exist_ok=True)
    cfg = cfg.with_(out_dir=str(run_dir))
    files = {}
    for name, conf in container_configs(cfg, secure).items():
        f = run_dir / "config" / f"{name}.json"
        f.write_text(json.dumps(conf, indent=2) + "\n")
        f.chmod(0o644)          # the containers' user (uid 10001) reads them
        files[name] = f
    (run_dir / "run.json").write_text(json.dumps(cfg.as_dict(), indent=2) + "\n")
    return files


def template_text(name: str) -> str:
    return resources.files("ballplate.deploy_templates").joinpath(name).read_text()


def source_tree() -> Path | None:
    """The checkout this package was installed from (pip's direct_url.json of a local or editable install),
    if it still has deploy/Dockerfile: the build context of the compose file's ``build:`` entries."""
    from importlib import metadata

    try:
        raw = metadata.distribution("ballplate").read_text("direct_url.json")
    except metadata.PackageNotFoundError:
        raw = None
    candidates = []
    if raw:
        url = json.loads(raw).get("url", "")
        if url.startswith("file://"):
            candidates.append(Path(url[len("file://"):]))
    candidates.append(Path(__file__).resolve().parents[1])      # running from a source tree
    for c in candidates:
        if (c / "deploy" / "Dockerfile").is_file() and (c / "pyproject.toml").is_file():
            return c
    return None


@dataclass
class Deployment:
    directory: Path
    files: list[Path] = field(default_factory=list)
    build_context: Path | None = None
    secure: bool = False


def init(directory: str | Path, cfg, *, secure: bool = False, namespace: str = "ballplate",
         owner: int | None = None, source: str | Path | None = None) -> Deployment:
    """Write the deployment directory (see the module docstring). ``cfg``: the RunConfig of the run the
    configs describe. ``owner``: chown the run directory and the certificates to this uid (the containers'
    user, :data:`CONTAINER_UID`, needs to write the one and to read its key among the other)."""
    from ballplate import security

    d = Path(directory).resolve()
    if d.exists() and (not d.is_dir() or any(d.iterdir())):
        raise DeployError(f"{directory} already exists and is not an empty directory")
    ctx = Path(source).resolve() if source is not None else source_tree()
    if source is not None and not (ctx / "deploy" / "Dockerfile").is_file():
        raise DeployError(f"--source {source}: no deploy/Dockerfile there (a ballplate checkout is the build context)")
    container_configs(cfg)      # refuses a fixed-duration scenario or a fault before anything is written
    if owner is not None and os.geteuid() != 0 and owner != os.geteuid():
        raise DeployError(f"--owner {owner}: chown to another user needs root")
    dep = Deployment(d, build_context=ctx, secure=secure)
    d.mkdir(parents=True, exist_ok=True)
    for tpl, rel in TEMPLATES.items():
        f = d / rel
        f.parent.mkdir(parents=True, exist_ok=True)
        f.write_text(template_text(tpl))
        dep.files.append(f)
    run_dir = d / "run"
    (run_dir / "logs").mkdir(parents=True)
    dep.files += list(write_configs(run_dir, cfg, secure).values()) + [run_dir / "run.json"]
    env = {"COMPOSE_FILE": "docker-compose.yml" + (":secure/docker-compose.secure.yml" if secure else ""),
           "BALLPLATE_RUN_DIR": str(run_dir), "BALLPLATE_NAMESPACE": namespace}
    if secure:
        st = security.write_secure_config(d / "secure" / "generated", namespace=namespace,
                                          listen=["tls/0.0.0.0:7447"], cert_dir=security.CONTAINER_SECURE_DIR)
        env["BALLPLATE_SECURE_DIR"] = str(st.directory.resolve())
        dep.files += sorted(st.directory.iterdir())
    if ctx is not None:
        env["BALLPLATE_BUILD_CONTEXT"] = str(ctx)
    lines = ["# Written by `ballplate deploy init`: docker compose reads this file from this directory.",
             "# BALLPLATE_BUILD_CONTEXT: the ballplate checkout `docker compose build` builds deploy/Dockerfile in."]
    lines += [f"{k}={v}" for k, v in env.items()]
    (d / ".env").write_text("\n".join(lines) + "\n")
    dep.files.append(d / ".env")
    if owner is not None:
        try:
            for p in [run_dir, *run_dir.rglob("*")]:
                os.chown(p, owner, -1)
            if secure:   # each container's user reads its own key (0600)
                for p in [d / "secure" / "generated", *(d / "secure" / "generated").iterdir()]:
                    os.chown(p, owner, -1)
        except PermissionError as exc:
            raise DeployError(f"--owner {owner}: {exc.strerror} (chown needs root)") from None
    return dep


def node_alive(name: str, timeout: float = 3.0) -> tuple[bool, str]:
    """(alive, why): whether node ``name``'s liveliness token is on the bus ``BusConfig.from_env()`` names."""
    import zenoh

    from ballplate_common import keys
    from ballplate_runtime.bus import BusConfig

    bus = BusConfig.from_env()
    try:
        session = zenoh.open(bus.zenoh_config())
    except zenoh.ZError as exc:
        return False, f"cannot reach the router at {', '.join(bus.connect)}: {str(exc).split('  at ')[0]}"
    try:
        key = keys.NODE_ALIVE.key(bus.namespace, node=name)
        for reply in session.liveliness().get(key, timeout=timeout):
            if reply.ok is not None:
                return True, f"{name} is alive on {', '.join(bus.connect)} ({key})"
        return False, f"no liveliness token {key} on {', '.join(bus.connect)}"
    finally:
        session.close()
