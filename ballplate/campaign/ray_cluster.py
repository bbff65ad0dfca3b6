"""Starting a local Ray instance or joining a cluster (``--ray-address``), each failure one CampaignError line."""
from __future__ import annotations

import os
import socket
import sys
import threading
from typing import Any

from .config import CampaignConfig, CampaignError

RAY_CONNECT_TIMEOUT = 5.0       # wall s for the TCP probe of --ray-address
RAY_INIT_TIMEOUT = 60.0         # wall s for ray.init to join a reachable cluster
LOCAL_START_ATTEMPTS = 3        # starts of a local Ray instance before giving up (see start_ray)

def _probe(address: str) -> None:
    """``--ray-address`` must answer a TCP connect within RAY_CONNECT_TIMEOUT (ray.init would retry for a long
    time). ``auto`` (the cluster ``ray start`` left on this machine) is left to Ray."""
    if address == "auto":
        return
    hostport = address.split("://", 1)[-1].rstrip("/")
    host, sep, port = hostport.rpartition(":")
    if not sep or not port.isdigit():
        raise CampaignError(f"--ray-address {address}: expected HOST:PORT (e.g. 10.0.0.5:6379), ray://HOST:PORT "
                            f"or auto")
    try:
        with socket.create_connection((host.strip("[]"), int(port)), timeout=RAY_CONNECT_TIMEOUT):
            pass
    except OSError as exc:
        raise CampaignError(f"--ray-address {address}: cannot reach it ({exc.strerror or exc})") from None


def _end_own_children() -> None:
    """SIGKILL every process this one started (only Ray's, before any trial), by pid."""
    try:
        import psutil
    except ImportError:
        return
    for child in psutil.Process().children(recursive=True):
        try:
            child.kill()
        except psutil.Error:
            pass


def start_ray(cfg: CampaignConfig) -> int:
    """Start (local) or join (``--ray-address``) Ray; the number of trials to keep in flight."""
    import logging

    import ray

    opts: dict[str, Any] = {"include_dashboard": False, "log_to_driver": False, "logging_level": logging.ERROR,
                            "namespace": "ballplate-campaign"}
    if cfg.ray_address is None:
        workers = cfg.workers or len(os.sched_getaffinity(0))
        # "local": always a new instance of its own, never a cluster `ray start` left on this machine
        opts.update(address="local", num_cpus=workers, object_store_memory=256 * 1024 * 1024)
    else:
        _probe(cfg.ray_address)
        opts["address"] = cfg.ray_address
    err: list[BaseException] = []

    def init() -> None:
        try:
            ray.init(**opts)
        except BaseException as exc:   # reported by the caller
            err.append(exc)

    # Ray's C++ core logs its connection retries straight to fd 2 (a line a second): kept off the terminal
    # while joining, so that a failure is the one line below
    sys.stderr.flush()
    saved = os.dup(2)
    devnull = os.open(os.devnull, os.O_WRONLY)
    os.dup2(devnull, 2)
    try:
        if cfg.ray_address is None:
            # in the main thread: Ray ties the processes of a local instance to the life of the thread that
            # started them (PR_SET_PDEATHSIG acts per thread), so a helper thread's exit would end them
            th = None
            for _ in range(LOCAL_START_ATTEMPTS):
                err.clear()
                init()
                # Ray gives its raylet a fixed 30 s to register, which a machine at load 30 can miss
                if not err or "timed out during startup" not in str(err[0]):
                    break
                ray.shutdown()
                _end_own_children()   # what the failed start left running (GCS, raylet): ours, by pid
        else:
            th = threading.Thread(target=init, daemon=True)
            th.start()
            th.join(RAY_INIT_TIMEOUT)
    finally:
        os.dup2(saved, 2)
        os.close(saved)
        os.close(devnull)
    if cfg.ray_address is None:
        if err:
            why = (str(err[0]).strip().splitlines() or [type(err[0]).__name__])[0]
            raise CampaignError(f"cannot start a local Ray instance: {why[:200]}")
        return int(opts["num_cpus"])
    if th.is_alive():
        raise CampaignError(f"--ray-address {cfg.ray_address}: no Ray cluster joined within "
                            f"{RAY_INIT_TIMEOUT:g} s")
    if err:
        first = (str(err[0]).strip().splitlines() or [type(err[0]).__name__])[0]
        raise CampaignError(f"--ray-address {cfg.ray_address}: {first[:200]}")
    return cfg.workers or max(1, int(ray.cluster_resources().get("CPU", 1)))
