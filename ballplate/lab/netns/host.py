"""This host's side of the namespaces, outside any :class:`~.topology.Topology`: finding and running ``ip`` and
``nft`` whatever the caller's PATH, whether namespaces (and nftables) work here at all, the one nft table every
link condition goes in, joining a namespace from a thread, stopping a process, and deleting the namespaces a
killed run left behind."""
from __future__ import annotations

import contextlib
import ctypes
import os
import re
import secrets
import shutil
import signal
import subprocess
import threading
from pathlib import Path
from typing import Any, Callable, Sequence, TypeVar

T = TypeVar("T")

CLONE_NEWNET = 0x40000000


# ip and nft live in the sbin directories, which a minimal PATH (CI's `env -i PATH=...`) leaves out: every
# command this module runs gets them appended, so it finds root's tools without depending on the caller's PATH.
_SBIN = ("/usr/local/sbin", "/usr/sbin", "/sbin")


def system_path(path: str | None = None) -> str:
    """``path`` (default: this process's PATH) with the sbin directories appended where missing."""
    parts = [p for p in (os.environ.get("PATH", "") if path is None else path).split(os.pathsep) if p]
    return os.pathsep.join([*parts, *(d for d in _SBIN if d not in parts)])


def system_tool(name: str) -> str | None:
    """Absolute path of a system tool (``ip``, ``nft``), looked up on :func:`system_path`."""
    return shutil.which(name, path=system_path())


class NetnsError(RuntimeError):
    """A namespace / link / nft operation failed (the message carries the command and its stderr)."""


def _run(argv: Sequence[str], *, input: str | None = None, check: bool = True,
         timeout: float = 30.0) -> subprocess.CompletedProcess:
    p = subprocess.run(list(argv), input=input, capture_output=True, text=True, timeout=timeout,
                       env={**os.environ, "PATH": system_path()})
    if check and p.returncode != 0:
        raise NetnsError(f"{' '.join(argv)} failed ({p.returncode}): {p.stderr.strip() or p.stdout.strip()}")
    return p


# ------------------------------------------------------------------ availability
_REASONS: dict[str, str | None] = {}


def unavailable_reason(nft: bool = False) -> str | None:
    """Why namespaces (and, with ``nft=True``, nftables loss rules) cannot be used here, or None.
    Actually creates a scratch namespace (and an nft table in it) to find out; cached per process."""
    key = "nft" if nft else "netns"
    if key in _REASONS:
        return _REASONS[key]
    reason: str | None = None
    if os.geteuid() != 0:
        reason = "network namespaces need root (euid != 0)"
    elif system_tool("ip") is None:
        reason = "`ip` not found (Debian package iproute2)"
    elif nft and system_tool("nft") is None:
        reason = "`nft` not found (Debian package nftables)"
    else:
        name = f"bpnprobe{os.getpid()}{secrets.token_hex(2)}"
        try:
            _run(["ip", "netns", "add", name])
        except (NetnsError, OSError, subprocess.SubprocessError) as exc:
            reason = f"cannot create a network namespace: {exc}"
        else:
            try:
                _run(["ip", "-n", name, "link", "add", "p0", "type", "veth", "peer", "name", "p1"])
                if nft:
                    _run(["ip", "netns", "exec", name, "nft", "-f", "-"], input=_nft_base())
            except (NetnsError, OSError, subprocess.SubprocessError) as exc:
                reason = f"{'nftables' if nft else 'veth'} unusable in a namespace: {exc}"
            finally:
                _run(["ip", "netns", "del", name], check=False)
    _REASONS[key] = reason
    return reason


# the one table and chain of every loss and counter rule (:mod:`.conditions`); unavailable_reason creates the
# same one to find out whether nft works in a namespace
NFT_TABLE = "ballplate_impair"
NFT_CHAIN = "ingress"


def _nft_base() -> str:
    return (f"add table inet {NFT_TABLE}\n"
            f"add chain inet {NFT_TABLE} {NFT_CHAIN} "
            "{ type filter hook prerouting priority -300; policy accept; }\n")


def in_netns(netns: str, fn: Callable[[], T]) -> T:
    """Call ``fn`` in a short-lived thread that has joined network namespace ``netns`` (a full name, as
    in ``ip netns list``). Sockets created there stay in that namespace and work from any thread, so
    the calling process can talk inside a namespace without a subprocess (see :meth:`Topology.socket`)."""
    out: dict[str, Any] = {}

    def target() -> None:
        try:
            fd = os.open(f"/run/netns/{netns}", os.O_RDONLY)
            try:
                if hasattr(os, "setns"):          # Python >= 3.12
                    os.setns(fd, CLONE_NEWNET)
                else:
                    libc = ctypes.CDLL(None, use_errno=True)
                    if libc.setns(fd, CLONE_NEWNET) != 0:
                        err = ctypes.get_errno()
                        raise OSError(err, f"setns({netns}): {os.strerror(err)}")
            finally:
                os.close(fd)
            out["value"] = fn()
        except BaseException as exc:  # re-raised in the caller
            out["error"] = exc

    t = threading.Thread(target=target, name=f"netns-{netns}", daemon=True)
    t.start()
    t.join()
    if "error" in out:
        raise out["error"]
    return out["value"]


def _stop_proc(proc: subprocess.Popen, timeout: float = 5.0) -> int | None:
    """SIGTERM, wait, then SIGKILL this one process (by its pid)."""
    if proc.poll() is None:
        with contextlib.suppress(ProcessLookupError):
            proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(timeout)
        except subprocess.TimeoutExpired:
            with contextlib.suppress(ProcessLookupError):
                proc.kill()
            with contextlib.suppress(subprocess.TimeoutExpired):
                proc.wait(timeout)
    return proc.returncode


def cleanup(prefix: str) -> list[str]:
    """Delete the namespaces called ``<prefix>-*`` (left behind by a run that was killed before its
    teardown), after SIGKILLing the processes inside them. Returns the names deleted."""
    if not re.match(r"^[a-z0-9][a-z0-9_]{3,}$", prefix):
        raise ValueError(f"give the exact prefix of one run (at least 4 characters), not {prefix!r}")
    listing = _run(["ip", "netns", "list"]).stdout.split("\n")
    mine = [l.split()[0] for l in listing if l.strip() and l.split()[0].startswith(prefix + "-")]
    for ns in mine:
        for pid in _run(["ip", "netns", "pids", ns], check=False).stdout.split():
            with contextlib.suppress(ProcessLookupError, ValueError, PermissionError):
                os.kill(int(pid), signal.SIGKILL)
    for ns in mine:
        _run(["ip", "netns", "del", ns], check=False)
    for d in Path("/dev/shm").glob(f"{prefix}-*.shm"):
        shutil.rmtree(d, ignore_errors=True)
    return mine
