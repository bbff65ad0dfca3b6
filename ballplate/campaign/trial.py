"""One trial: its ``ballplate run`` argv, run to its end or its timeout in a process group of its own (the Ray
task, :func:`run_trial`), its outcome read from the run's verdict and ground truth, its records packed when it
ran on another host."""
from __future__ import annotations

import hashlib
import io
import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import tarfile
import tempfile
import time
from pathlib import Path
from typing import Any

from .config import CampaignConfig
from .draws import _num

TERM_GRACE = 60.0               # wall s a timed-out trial's launcher gets after SIGTERM to complete its records

def trial_argv(cfg: CampaignConfig, trial: dict[str, Any], out: str | Path,
               python: str | None = None) -> list[str]:
    """The ``ballplate run`` of one trial: ``[python, -m, ballplate, run, ...]``, values as ``--opt=value`` (a
    negative number is never taken for an option)."""
    argv = [python or sys.executable, "-m", "ballplate", "run", "--scenario", "custom",
            f"--start={trial['start'][0]!r},{trial['start'][1]!r}",
            f"--goal={trial['goal'][0]!r},{trial['goal'][1]!r}",
            "--goal-rotation=" + ",".join(repr(v) for v in trial["goal_rotation"]),
            "--planner", cfg.planner, "--controller", cfg.controller, "--driver", cfg.driver, "--ball", cfg.ball,
            "--clock", "lockstep", "--seed", str(trial["seed"]), "--realism", cfg.realism]
    for key, value in trial["perturb"].items():
        argv.append(f"--perturb={key}={_num(value)}")
    if cfg.duration is not None:
        argv.append(f"--duration={cfg.duration!r}")
    if cfg.tolerance_mm is not None:
        argv.append(f"--tolerance-mm={cfg.tolerance_mm!r}")
    if cfg.tolerance_rad is not None:
        argv.append(f"--tolerance-rad={cfg.tolerance_rad!r}")
    if cfg.calibrate:
        argv.append("--calibrate")
    return [*argv, "--out", str(out)]


def judged_ground_truth(run_dir: str | Path, end_time: float | None) -> list[str]:
    """ground_truth.csv's header and rows up to the run's end (``report.json``'s ``end_time``): what the verdict
    was made from. Rows after it are the shutdown tail (the robot runs on until the launcher's SIGTERM reaches
    it, as long as stopping takes), which no figure uses."""
    path = Path(run_dir) / "ground_truth.csv"
    try:
        lines = path.read_text().splitlines()
    except OSError:
        return []
    if not lines or end_time is None:
        return lines
    out = [lines[0]]
    for line in lines[1:]:
        try:
            t = float(line.split(",", 1)[0])
        except ValueError:
            break
        if t > end_time + 1e-9:
            break
        out.append(line)
    return out


def pack_dir(path: Path) -> bytes:
    buf = io.BytesIO()
    with tarfile.open(fileobj=buf, mode="w:gz", compresslevel=1) as tar:
        tar.add(str(path), arcname=".")
    return buf.getvalue()


def unpack_dir(data: bytes, dest: Path) -> None:
    """Unpack a trial's records (from another host) into ``dest``: regular files and folders inside it only."""
    dest.mkdir(parents=True, exist_ok=True)
    with tarfile.open(fileobj=io.BytesIO(data), mode="r:gz") as tar:
        if hasattr(tarfile, "data_filter"):   # Python >= 3.11.4 (and the 3.8-3.10 backports)
            tar.extractall(dest, filter="data")
            return
        root = Path(dest).resolve()
        for member in tar.getmembers():       # the data filter's main rules, by hand
            target = (root / member.name).resolve()
            if not (member.isfile() or member.isdir()) or (target != root and root not in target.parents):
                raise ValueError(f"trial records: refusing {member.name!r} (not a plain file inside the folder)")
        tar.extractall(dest)


def _exec_with_pdeathsig(argv: list[str]) -> list[str]:
    """The trial's launcher dies with the Ray worker that started it (a cancelled or killed task), and its own
    processes die with it (``ballplate.stack``): nothing of a trial outlives the campaign."""
    from ballplate.stack import _EXEC_WITH_PDEATHSIG

    return [sys.executable, "-c", _EXEC_WITH_PDEATHSIG, str(os.getpid()), *argv[1:]]


STARTUP_RETRIES = 1
"""A trial whose stack did not come up within the launcher's start-up timeout (a process still importing on a
machine loaded far beyond its cores) is run again this many times: it never started its problem, and the
rerun is the same lockstep run (same seed), so nothing is chosen by retrying. Any other failure stands."""


def run_trial(argv: list[str], run_dir: str, driver_host: str, timeout: float,
              env_overrides: dict[str, str | None] | None = None) -> dict[str, Any]:
    """:func:`run_trial_once`, again (up to STARTUP_RETRIES) while the stack did not come up in time; the result
    says how many ``attempts`` it took and why the earlier ones were dropped (``retried``)."""
    retried: list[str] = []
    while True:
        res = run_trial_once(argv, run_dir, driver_host, timeout, env_overrides)
        if (len(retried) >= STARTUP_RETRIES or res.get("status") != "failed"
                or "not up on the bus after" not in str(res.get("reason") or "")):
            return {**res, "attempts": len(retried) + 1, "retried": retried}
        retried.append(str(res.get("reason")).split(" (log:")[0])


def run_trial_once(argv: list[str], run_dir: str, driver_host: str, timeout: float,
                   env_overrides: dict[str, str | None] | None = None) -> dict[str, Any]:
    """Run one trial (``argv`` without its ``--out DIR``) to its end or ``timeout`` wall s and return its outcome:
    one attempt of the Ray task (:func:`run_trial`). ``run_dir``: where the records belong (DIR/trials/NNNN on
    the driver's machine); on another host they are written to a temporary directory and returned packed
    (``"records"``).
    ``env_overrides``: environment values to set (None: remove) so the trial sees the driver's environment, not
    the Ray worker's (Ray sets e.g. OMP_NUM_THREADS)."""
    local = socket.gethostname() == driver_host and Path(run_dir).parent.is_dir()
    tmp = None if local else tempfile.mkdtemp(prefix="ballplate-trial-")
    out = Path(run_dir) if local else Path(tmp) / "run"
    if local and out.exists():       # an interrupted attempt's leftovers (a finished trial is never rerun)
        shutil.rmtree(out)
    python = sys.executable
    command = [python, *argv[1:], "--out", run_dir]      # what reproduces it (records where they came back)
    env = dict(os.environ)
    for k, v in (env_overrides or {}).items():
        if v is None:
            env.pop(k, None)
        else:
            env[k] = v
    env.pop("BALLPLATE_ZENOH_CONNECT", None)   # the trial's stack is its own: never a router from the environment
    started = time.time()
    t0 = time.monotonic()
    res: dict[str, Any] = {"command": command, "host": socket.gethostname(), "started_at": started}
    timed_out = False
    try:
        proc = subprocess.Popen(_exec_with_pdeathsig([python, *argv[1:], "--out", str(out)]),
                                stdin=subprocess.DEVNULL, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                env=env, process_group=0)
    except OSError as exc:
        return {**res, "status": "crashed", "success": False, "exit_code": None,
                "reason": f"cannot start the run: {exc}", "wall_s": 0.0, "finished_at": time.time()}
    try:
        stdout, stderr = proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        timed_out = True
        for sig, wait in ((signal.SIGTERM, TERM_GRACE), (signal.SIGKILL, 10.0)):
            try:
                os.killpg(proc.pid, sig)
            except ProcessLookupError:
                pass
            try:
                stdout, stderr = proc.communicate(timeout=wait)
                break
            except subprocess.TimeoutExpired:
                continue
        else:
            stdout, stderr = b"", b""
    res["wall_s"] = time.monotonic() - t0
    res["finished_at"] = time.time()
    res["exit_code"] = proc.returncode
    if out.is_dir():
        (out / "campaign-trial.log").write_bytes(b"$ " + " ".join(command).encode() + b"\n--- stdout\n" + stdout
                                                  + b"--- stderr\n" + stderr)
    res.update(_outcome(out, proc.returncode, stderr.decode("utf-8", "replace"), timed_out, timeout))
    if tmp is not None:
        try:
            if out.is_dir():
                res["records"] = pack_dir(out)
        finally:
            shutil.rmtree(tmp, ignore_errors=True)
    return res


def _outcome(out: Path, code: int | None, stderr: str, timed_out: bool, timeout: float) -> dict[str, Any]:
    try:
        rep = json.loads((out / "report.json").read_text())
    except (OSError, ValueError):
        rep = None
    last = next((ln for ln in reversed(stderr.strip().splitlines()) if ln.strip()), "")
    res: dict[str, Any] = {"final_position_error": None, "final_orientation_error": None, "end_time": None,
                           "sim_s": None, "ground_truth_sha256": None, "ground_truth_rows": 0}
    if rep is not None:
        m = rep.get("metrics") or {}
        res["final_position_error"] = m.get("final_position_error")      # ground truth (report.compute_metrics)
        res["final_orientation_error"] = m.get("final_orientation_error")
        res["end_time"] = rep.get("end_time")
        st = m.get("sim_time") or None
        res["sim_s"] = (st[1] - st[0]) if st else None
        rows = judged_ground_truth(out, rep.get("end_time"))
        res["ground_truth_rows"] = max(0, len(rows) - 1)
        res["ground_truth_sha256"] = hashlib.sha256(("\n".join(rows) + "\n").encode()).hexdigest() if rows else None
    if timed_out:
        return {**res, "status": "timeout", "success": False,
                "reason": f"exceeded --trial-timeout {timeout:g} s (wall)"
                          + (f"; the run then ended {rep.get('status')}" if rep else "")}
    if rep is None:
        status = "refused" if code == 2 else "crashed"
        return {**res, "status": status, "success": False,
                "reason": f"run exited {code} without report.json" + (f": {last}" if last else "")}
    status = rep.get("status")
    ok = code == 0 and status == "completed"
    if status not in ("completed", "failed"):
        return {**res, "status": "interrupted" if status == "interrupted" else "crashed", "success": False,
                "reason": f"run ended {status} (exit {code}): {rep.get('end_reason')}"}
    return {**res, "status": status, "success": ok, "reason": rep.get("end_reason")}
