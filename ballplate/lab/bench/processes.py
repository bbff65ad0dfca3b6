"""The bench's helper processes (the ``*_process`` modules of this package, each run with ``python -m``):
how to start one, wait until it is ready, and stop it."""
from __future__ import annotations

import socket
import subprocess
import sys


def helper_argv(module: str) -> list[str]:
    """argv that runs the helper ``module`` of this package (e.g. ``router_process``) in a new interpreter."""
    return [sys.executable, "-m", f"{__package__}.{module}"]


def free_endpoint() -> str:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return f"tcp/127.0.0.1:{s.getsockname()[1]}"


def spawn_helper(module: str, *args: str) -> subprocess.Popen:
    """Start the helper ``module`` and wait for the ``ready`` line it prints once it serves."""
    p = subprocess.Popen([*helper_argv(module), *args], stdout=subprocess.PIPE, text=True)
    line = p.stdout.readline() if p.stdout else ""
    if line.strip() != "ready":
        p.kill()
        p.wait()
        raise RuntimeError(f"bench helper process failed to start ({line!r})")
    return p


def stop_processes(*procs: subprocess.Popen) -> None:
    """SIGTERM each, then wait (SIGKILL after 10 s)."""
    for p in procs:
        if p.poll() is None:
            p.terminate()
    for p in procs:
        try:
            p.wait(timeout=10)
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait()
