"""``ballplate analyze controllability [--json]``: Kalman ranks of the force- and torque-controlled plate models
(paper Appendix II), computed from the models' linearizations at the origin."""
from __future__ import annotations

import json


def register(sub) -> None:
    p = sub.add_parser("analyze", help="analyses of the ball-plate models")
    analyses = p.add_subparsers(dest="analysis", metavar="ANALYSIS", parser_class=type(p))
    analyses.required = True
    c = analyses.add_parser("controllability", help="Kalman rank of the force- and torque-controlled plate models")
    c.add_argument("--json", action="store_true", help='print {"force": {"rank", "states"}, "torque": {...}}')
    c.set_defaults(func=run_controllability)


def run_controllability(args) -> int:
    from ballplate_common.models.controllability import controllability_report

    report = controllability_report()
    if args.json:
        print(json.dumps({name: r.as_dict() for name, r in report.items()}))
        return 0
    labels = {"force": "force-controlled plate (eq. 17)", "torque": "torque-controlled plate at the origin (eq. 19)"}
    for name, r in report.items():
        s = r.singular_values
        kept = s[r.rank - 1] / s[0] if r.rank else 0.0
        dropped = f", largest dropped {s[r.rank] / s[0]:.1e}" if r.rank < len(s) else ""
        verdict = "controllable" if r.controllable else "not controllable"
        print(f"{labels[name]}: Kalman rank {r.rank} of {r.states}, {verdict} "
              f"(sigma/sigma_1: smallest kept {kept:.1e}{dropped}; tolerance {r.rtol:g})")
    return 0
