"""Bench helper process: one stack, exactly as ``ballplate run`` runs it (``Launcher(cfg).run()``), plus the
bench's per-process config overrides (timing logs); prints one JSON line with the outcome.

``python -m ballplate.lab.bench.stack_process SPEC`` (SPEC: the JSON file :func:`.stack_runs.run_stack` writes)."""
from __future__ import annotations

import json
import sys


def main(argv: list[str] | None = None) -> None:
    from ballplate.launcher import Launcher
    from ballplate.scenarios import RunConfig

    spec_path = (sys.argv[1:] if argv is None else argv)[0]
    spec = json.loads(open(spec_path).read())
    if not spec["figures"]:   # made after the processes stopped: no measured figure depends on them
        import ballplate.figures
        ballplate.figures.run_figures = lambda *a, **k: []
    cfg = RunConfig.build(spec["scenario"], **spec["build"])
    with open(spec["progress"], "w") as progress:
        res = Launcher(cfg, overrides=spec["overrides"], progress=progress, tty=False,
                       bus_priority=spec.get("bus_priority", 0)).run()
    rep = res.report or {}
    sim = (rep.get("metrics") or {}).get("sim_time")
    print(json.dumps({"exit_code": res.exit_code, "status": res.status, "end_reason": res.end_reason,
                      "launcher_wall_s": rep.get("wall_time"),
                      "sim_s": sim[-1] - sim[0] if isinstance(sim, list) and len(sim) == 2 else None,
                      "error": (res.error or "").splitlines()[0] if res.error else None}), flush=True)


if __name__ == "__main__":
    main()
