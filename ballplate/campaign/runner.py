"""The whole campaign: its DIR (new, or ``--resume``d), its trials as Ray tasks kept ``workers`` in flight, the
progress line, campaign.json rewritten after every finished trial, and Ctrl-C / SIGTERM leaving it consistent."""
from __future__ import annotations

import json
import os
import shutil
import signal
import socket
import sys
import time
from dataclasses import fields
from pathlib import Path
from typing import Any, Callable, TextIO

from ballplate_common.realism import Realism

from .config import CampaignConfig, CampaignError
from .draws import draw_trial
from .figure import campaign_figure
from .ray_cluster import start_ray
from .summary import _dur, summarize, write_outputs
from .trial import run_trial, trial_argv, unpack_dir

RESULTS_FIELDS = ("trials", "seed", "realism", "perturb", "spread", "planner", "controller", "driver", "ball",
                  "duration", "tolerance_mm", "tolerance_rad", "calibrate")
"""The config fields that define the trials and their verdicts: ``--resume`` refuses a DIR made with others
(``trials`` may grow: the draws of trial i do not depend on N)."""

def load_previous(cfg: CampaignConfig, out: Path) -> dict[int, dict[str, Any]]:
    """``--resume``: the finished trials of DIR/campaign.json, which must be of the same campaign."""
    try:
        old = json.loads((out / "campaign.json").read_text())
    except FileNotFoundError:
        raise CampaignError(f"--resume: {out} has no campaign.json") from None
    except (OSError, ValueError) as exc:
        raise CampaignError(f"--resume: {out}/campaign.json is unreadable ({exc})") from None
    mine = cfg.as_dict()
    # a key an older campaign.json lacks had its field's default then (e.g. calibrate: False)
    defaults = {f.name: f.default for f in fields(CampaignConfig)}
    for k in RESULTS_FIELDS:
        if k != "trials" and old.get("config", {}).get(k, defaults[k]) != mine[k]:
            raise CampaignError(f"--resume: {out} is a campaign with {k} = {old.get('config', {}).get(k)!r}, "
                                f"not {mine[k]!r}")
    return {int(r["trial"]): r for r in old.get("results", []) if int(r["trial"]) < cfg.trials}


def check_out(cfg: CampaignConfig, resume: bool) -> Path:
    out = Path(cfg.out)
    if out.exists() and not out.is_dir():
        raise CampaignError(f"--out {cfg.out} exists and is not a directory")
    if not resume and out.is_dir() and any(out.iterdir()):
        raise CampaignError(f"--out {cfg.out} is not empty (--resume continues the campaign in it)")
    if resume and not (out / "campaign.json").is_file():
        raise CampaignError(f"--resume: {cfg.out} has no campaign.json")
    return out


class _Progress:
    """trials done, running, successes, ETA: one updating line on a TTY, a line per finished trial on a pipe."""

    def __init__(self, stream: TextIO, total: int, done0: int):
        from ballplate.progress import Progress

        self.p, self.total, self.done0, self.t0 = Progress(stream, interval=60.0), total, done0, time.monotonic()

    def show(self, done: int, running: int, successes: int) -> None:
        new = done - self.done0
        el = time.monotonic() - self.t0
        eta = "n/a" if new <= 0 else _dur(el / new * (self.total - done))
        self.p.show(f"campaign: {done}/{self.total} done, {running} running, {successes} successes, "
                    f"{_dur(el)} elapsed, ETA {eta}", key=f"{done}")

    def finish(self) -> None:
        self.p.finish()


def run_campaign(cfg: CampaignConfig, *, resume: bool = False, progress: TextIO | None = None,
                 on_result: Callable[[dict[str, Any]], None] | None = None) -> tuple[dict[str, Any], int]:
    """The whole campaign: (campaign.json's object, exit status: 0 when every trial ran, 130 interrupted)."""
    cfg.check()
    out = check_out(cfg, resume)
    results = load_previous(cfg, out) if resume else {}
    trials = [draw_trial(cfg, i) for i in range(cfg.trials)]
    todo = [t for t in trials if t["trial"] not in results]
    wall_prev = 0.0
    if resume:
        try:
            wall_prev = float(json.loads((out / "campaign.json").read_text()).get("wall_s") or 0.0)
        except (OSError, ValueError):
            pass
    # Ray first: a cluster that cannot be joined is a user error before DIR is written to
    workers = start_ray(cfg) if todo else 0
    if todo:
        from dataclasses import replace

        cfg = replace(cfg, workers=workers)   # campaign.json says how many ran at once
    (out / "trials").mkdir(parents=True, exist_ok=True)
    stream_ = progress or sys.stderr
    if resume:
        print(f"campaign: resuming {out}: {len(results)} of {cfg.trials} trials finished, {len(todo)} to run",
              file=stream_)
    t0 = time.monotonic()
    interrupted = False

    def save() -> dict[str, Any]:
        s = summarize(cfg, results, wall_prev + time.monotonic() - t0, interrupted)
        write_outputs(out, s)
        return s

    summary = save()
    if not todo:
        campaign_figure(summary, out / "campaign.png")
        return summary, 0
    import ray

    previous_term = signal.signal(signal.SIGTERM, signal.default_int_handler)   # SIGTERM: as Ctrl-C
    # SIGINT explicitly too: a campaign started in the background by a script inherits SIGINT ignored (POSIX
    # shells do that to asynchronous commands) and would not stop for a `kill -INT` (seen: a `pkill -INT` ignored)
    previous_int = signal.signal(signal.SIGINT, signal.default_int_handler)
    task = ray.remote(num_cpus=1, max_retries=0)(run_trial)
    host = socket.gethostname()
    # the trial's environment is the driver's, not the Ray worker's (which sets thread counts of its own)
    env_fix: dict[str, str | None] = {k: os.environ.get(k) for k in ("OMP_NUM_THREADS", "MKL_NUM_THREADS",
                                                                      "OPENBLAS_NUM_THREADS", "BALLPLATE_LOG")}
    bar = _Progress(stream_, cfg.trials, len(results))
    pending: dict[Any, dict[str, Any]] = {}
    queue = list(todo)
    try:
        while queue or pending:
            while queue and len(pending) < workers:
                t = queue.pop(0)
                run_dir = (out / "trials" / f"{t['trial']:04d}").resolve()
                argv = trial_argv(cfg, t, run_dir)[:-2]
                pending[task.remote(argv, str(run_dir), host, cfg.trial_timeout, env_fix)] = {
                    **t, "run_dir": str(run_dir), "argv": argv}
            bar.show(len(results), len(pending), sum(1 for r in results.values() if r.get("success")))
            ready, _ = ray.wait(list(pending), num_returns=1, timeout=5.0)
            for ref in ready:
                t = pending.pop(ref)
                try:
                    res = ray.get(ref)
                except Exception as exc:   # the task itself failed (worker died, node lost): a crashed trial
                    first = (str(exc).strip().splitlines() or [type(exc).__name__])[0]
                    res = {"status": "crashed", "success": False, "reason": f"ray: {first[:200]}",
                           "exit_code": None, "command": [*t["argv"], "--out", t["run_dir"]]}
                records = res.pop("records", None)
                if records is not None:
                    dest = Path(t["run_dir"])
                    shutil.rmtree(dest, ignore_errors=True)
                    unpack_dir(records, dest)
                r = {"trial": t["trial"], "seed": t["seed"], "start": t["start"], "goal": t["goal"],
                     "goal_rotation": t["goal_rotation"],
                     "realism": {"profile": cfg.realism, "perturb": t["perturb"],
                                 "values": Realism(cfg.realism, dict(t["perturb"])).values},
                     "status": res.get("status"), "success": bool(res.get("success")),
                     "reason": res.get("reason"),
                     "final_position_error": res.get("final_position_error"),
                     "final_orientation_error": res.get("final_orientation_error"),
                     "run_dir": os.path.relpath(t["run_dir"], out.resolve()),
                     "command": res.get("command"),
                     **{k: res.get(k) for k in ("exit_code", "end_time", "sim_s", "wall_s", "started_at",
                                                "finished_at", "host", "ground_truth_sha256",
                                                "ground_truth_rows", "attempts", "retried")}}
                results[t["trial"]] = r
                summary = save()
                if on_result is not None:
                    on_result(r)
            if ready:
                bar.show(len(results), len(pending), sum(1 for r in results.values() if r.get("success")))
    except KeyboardInterrupt:
        interrupted = True
        for ref in pending:   # the Ray worker dies; its trial's launcher gets SIGTERM (PDEATHSIG), then its stack
            try:
                ray.cancel(ref, force=True)
            except Exception:
                pass
    finally:
        bar.finish()
        signal.signal(signal.SIGTERM, previous_term)
        signal.signal(signal.SIGINT, previous_int)
        summary = save()
        try:
            campaign_figure(summary, out / "campaign.png")
        except Exception as exc:   # the figure is a convenience: the records stand
            print(f"campaign: figure failed: {exc}", file=stream_)
        ray.shutdown()
    if interrupted:
        print(f"campaign: interrupted: {summary['finished']} of {cfg.trials} trials finished and recorded in "
              f"{out / 'campaign.json'}; --resume runs the rest", file=stream_)
        return summary, 130
    return summary, 0
