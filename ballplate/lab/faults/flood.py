"""The flood (``python -m ballplate.lab.faults flood``): malformed and out-of-range messages on every key of a
``ballplate keys --json`` table, from a separate process, to a loopback router only, bounded in count and
time; it prints what it sent (per key, per category, and whether the schema or only the receiving service's
range checks reject it). Every message it sends is checked to be invalid before it is sent.
"""
from __future__ import annotations

import argparse
import json
import math
import re
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from ballplate_common import messages as msgs

LOOPBACK = re.compile(r"^tcp/(127\.\d+\.\d+\.\d+|localhost|\[::1\]):\d+$")
NODE_NAMES = ("servo", "high-level", "robot")


def _templates(joint_names: list[str]) -> dict[str, msgs.Message]:
    """A valid, harmless message of every schema (phase not done, no error state, old seq numbers)."""
    n = len(joint_names)
    intr = msgs.CameraIntrinsicsMsg(width=64, height=48, fx=50.0, fy=50.0, cx=32.0, cy=24.0)
    eye = [1.0, 0, 0, 0, 0, 1.0, 0, 0, 0, 0, 1.0, 0, 0, 0, 0, 1.0]
    z = [0.0] * n
    out = [
        msgs.ClockTick(stamp=0.5, seq=1, period=0.005),
        msgs.ClockAck(stamp=0.5, seq=0, participant="servo", incarnation="0"),
        msgs.LifecycleState(stamp=0.5, node="servo", state="active"),
        msgs.JointState(stamp=0.5, name=list(joint_names), position=z, velocity=z, effort=z),
        msgs.JointCommand(stamp=0.5, position=z, velocity=z),
        msgs.StereoCalibrationMsg(stamp=0.5, left=intr, right=intr, world_from_left=eye, world_from_right=eye),
        msgs.StereoImagePair(stamp=0.5, width=16, height=16, left=bytes(256), right=bytes(256)),
        msgs.GroundTruth(stamp=0.5, position=[0.0, 0.0, 0.035], quaternion=[1.0, 0, 0, 0], plate_roll=0.0,
                         plate_pitch=0.0, **({"sim_time": 0.5} if "sim_time" in msgs.GroundTruth.__struct_fields__
                                             else {})),
        msgs.PlateSetpoint(stamp=0.5, roll=0.0, pitch=0.0),
        msgs.ServoStatus(stamp=0.5, mode="tracking", watchdog_tripped=False, plate_roll=0.0, plate_pitch=0.0,
                         setpoint_age=0.0, rejected=0, clamped=0),
        msgs.BallEstimate(stamp=0.5, x=0.0, y=0.0, vx=0.0, vy=0.0, measured=[], orientation=eye[:3] + eye[4:7]
                          + eye[8:11], tracking=True),
        msgs.HighLevelStatus(stamp=0.5, phase="tracking", segment=0, progress=0.5, reference=[0.0, 0.0],
                             tracking_error=0.0, orientation_error=0.0, rejected=0, done=False),
        msgs.NodeStatus(stamp=0.5, node="servo", state="active", counters={"frames": 0.0}),
        msgs.ArmDescriptionMsg(stamp=0.5, robot="flood", urdf="<robot name='flood'/>", ee_link="plate",
                               ee_from_plate=eye, world_from_base=eye, plate_center=[0.6, 0.0, 0.7],
                               home_position=z, joint_names=list(joint_names), position_lower=[-1.0] * n,
                               position_upper=[1.0] * n, velocity_limit=[1.0] * n, effort_limit=[1.0] * n),
    ]
    return {m.schema_name(): m for m in out}


def _float_paths(d: Any, path: tuple = ()) -> list[tuple]:
    out: list[tuple] = []
    if isinstance(d, dict):
        for k, v in d.items():
            out += _float_paths(v, path + (k,))
    elif isinstance(d, list):
        for i, v in enumerate(d):
            out += _float_paths(v, path + (i,))
    elif isinstance(d, float):
        out.append(path)
    return out


def _set(d: Any, path: tuple, value: Any) -> Any:
    import copy

    d = copy.deepcopy(d)
    cur = d
    for p in path[:-1]:
        cur = cur[p]
    cur[path[-1]] = value
    return d


# out-of-range values per schema (beyond what the schema's validate() accepts)
_RANGE: dict[str, list[dict[str, Any]]] = {
    "ClockTick": [{"period": 0.0}, {"period": 5.0}, {"period": -0.005}],
    "ClockAck": [{"participant": ""}, {"participant": "x" * 100}, {"incarnation": ""}],
    "LifecycleState": [{"node": ""}, {"node": "n" * 100}, {"detail": "d" * 5000}],
    "JointState": [{"name": []}, {"name": ["j"] * 40, "position": [0.0] * 40, "velocity": [0.0] * 40,
                                    "effort": [0.0] * 40}, {"position": [0.0]}],
    "JointCommand": [{"position": [10.0] * 7}, {"velocity": [100.0] * 7}, {"position": []},
                       {"position": [0.0] * 7, "velocity": [0.0] * 3}],
    "StereoCalibration": [{"world_from_left": [1.0] * 15}, {"left": {"width": 5, "height": 5, "fx": 50.0, "fy": 50.0,
                                                                        "cx": 2.0, "cy": 2.0, "distortion": []}},
                            {"right": {"width": 64, "height": 48, "fx": -50.0, "fy": 50.0, "cx": 32.0, "cy": 24.0,
                                       "distortion": []}}],
    "StereoImagePair": [{"width": 8, "height": 8, "left": bytes(64), "right": bytes(64)},
                          {"left": bytes(10)}, {"width": 10000}],
    "GroundTruth": [{"position": [0.0, 0.0]}, {"quaternion": [1.0, 0.0, 0.0, 0.0, 0.0]}, {"sim_time": -1.0}],
    "PlateSetpoint": [{"roll": 0.6}, {"pitch": -1.0}, {"roll_rate": 20.0}, {"pitch_rate": -11.0}],
    "ServoStatus": [{"plate_roll": 1.0}, {"setpoint_age": -5.0}, {"rejected": -1}, {"clamped": -3}],
    "BallEstimate": [{"orientation": [1.0] * 8}],
    "ArmDescription": [{"urdf": "not xml"}, {"position_lower": [5.0] * 7}, {"velocity_limit": [0.0] * 7},
                       {"home_position": [0.0] * 3}, {"ee_link": ""}],
    "HighLevelStatus": [{"progress": 1.5}, {"progress": -0.1}, {"tracking_error": -1.0}, {"segment": -1},
                          {"reference": [0.0, 0.0, 0.0]}, {"rejected": -2}, {"orientation_error": 4.0}],
}
_TYPE_ERRORS = [{"stamp": "soon"}, {"seq": 1.5}, {"seq": "x"}, {"stamp": None}]
CATEGORIES = ("random_bytes", "truncated", "wrong_version", "wrong_schema", "nan", "infinite", "out_of_range",
              "wrong_type")


def flood_payloads(schema: str, count: int, rng: np.random.Generator, templates: dict[str, msgs.Message],
                   joint_limits: tuple[np.ndarray, np.ndarray] | None = None) -> list[tuple[bytes, str, str]]:
    """``count`` payloads for a key of ``schema``: (payload, category, layer). Layer ``schema``: the bus's decode
    + validate() rejects it (checked here); ``service``: schema-valid but out of the receiving service's range
    (joint states of other joints or beyond the joint limits, which the servo and the high level refuse)."""
    import msgspec

    cls = type(templates[schema])
    base = msgspec.to_builtins(templates[schema], builtin_types=(bytes,))
    enc = msgs.encode(templates[schema])
    others = [m for s, m in templates.items() if s != schema]
    floats = _float_paths(base)
    out: list[tuple[bytes, str, str]] = []
    cats = list(CATEGORIES) + (["service_range"] if schema.startswith("JointState/") else [])
    k = 0
    while len(out) < count:
        cat = cats[k % len(cats)]
        k += 1
        layer = "schema"
        if cat == "random_bytes":
            p = rng.bytes(int(rng.integers(0, 300)))
        elif cat == "truncated":
            p = enc[: int(rng.integers(0, len(enc)))]
        elif cat == "wrong_version":
            name, v = schema.split("/")[0], int(schema.split("/")[1])
            others_v = [x for x in (0, v - 1, v + 1, v + 2, 99) if x != v and x >= 0]
            p = msgspec.msgpack.encode({**base, "schema": f"{name}/{others_v[int(rng.integers(len(others_v)))]}"})
        elif cat == "wrong_schema":
            p = msgs.encode(others[int(rng.integers(len(others)))])
        elif cat in ("nan", "infinite"):
            path = floats[int(rng.integers(len(floats)))]
            v = math.nan if cat == "nan" else float(rng.choice([math.inf, -math.inf]))
            p = msgspec.msgpack.encode(_set(base, path, v))
        elif cat == "out_of_range":
            choices = [{"stamp": -float(rng.uniform(1, 1e6))}, {"seq": -int(rng.integers(1, 1000))},
                       *_RANGE.get(schema.split("/")[0], [])]
            p = msgspec.msgpack.encode({**base, **choices[int(rng.integers(len(choices)))]})
        elif cat == "wrong_type":
            p = msgspec.msgpack.encode({**base, **_TYPE_ERRORS[int(rng.integers(len(_TYPE_ERRORS)))]})
        else:   # service_range (JointState): schema-valid, refused by every receiver's own checks
            layer = "service"
            n = len(base["name"])
            if rng.random() < 0.5 or joint_limits is None:
                d = {**base, "name": [f"flood_{i}" for i in range(n)]}
            else:
                lo, hi = joint_limits
                q = np.where(rng.random(n) < 0.5, lo - 0.5, hi + 0.5)
                d = {**base, "position": [float(v) for v in q]}
            d["stamp"] = float(rng.uniform(0.0, 1.0))
            p = msgspec.msgpack.encode(d)
        try:
            msgs.decode(cls, p)
            valid = True
        except msgs.MessageError:
            valid = False
        if valid != (layer == "service"):
            raise AssertionError(f"flood: a {cat} payload for {schema} is {'valid' if valid else 'invalid'}")
        out.append((p, cat, layer))
    return out


def flood(endpoint: str, table: list[dict[str, Any]], *, count: int, duration: float, seed: int = 0) -> dict[str, Any]:
    """Publish ``count`` malformed messages spread over ``duration`` wall s on every data key of ``table`` (its
    ``key`` entries are full key expressions, ``*`` standing for a node name)."""
    import zenoh

    from ballplate_runtime.bus import BusConfig

    if not LOOPBACK.match(endpoint):
        raise ValueError(f"flood: {endpoint!r} is not a loopback TCP endpoint (tcp/127.0.0.1:PORT)")
    if not (0 < count <= 1_000_000) or not (0 < duration <= 600):
        raise ValueError("flood: count must be in (0, 1e6], duration in (0, 600] s")
    from ballplate_common.station import StationConfig

    arm = StationConfig().arm_model()
    templates = _templates(list(arm.joint_names))
    limits = (np.asarray(arm.limits.lower, float), np.asarray(arm.limits.upper, float))
    rng = np.random.default_rng(seed)
    data_keys = [e for e in table if e.get("schema") in templates]
    if not data_keys:
        raise ValueError("flood: no data key of a known schema in the key table")
    per_key = max(1, count // len(data_keys))
    plan: list[tuple[str, str, bytes, str, str]] = []   # (key name, concrete key, payload, category, layer)
    for i, e in enumerate(data_keys):
        n = per_key + (1 if i < count - per_key * len(data_keys) else 0)
        prefix = e["key"]
        for j, (p, cat, layer) in enumerate(flood_payloads(e["schema"], n, rng, templates, limits)):
            concrete = prefix.replace("*", NODE_NAMES[j % len(NODE_NAMES)])
            plan.append((e["name"], concrete, p, cat, layer))
    order = rng.permutation(len(plan))
    cfg = BusConfig(connect=[endpoint]).zenoh_config()
    session = zenoh.open(cfg)
    sent: dict[str, dict[str, int]] = {}
    cats: dict[str, int] = {}
    wall0 = time.monotonic()
    try:
        pubs = {k: session.declare_publisher(k, congestion_control=zenoh.CongestionControl.BLOCK,
                                             reliability=zenoh.Reliability.RELIABLE)
                for k in sorted({c for _, c, _, _, _ in plan})}
        time.sleep(0.5)   # let the router learn the publishers' interest before the first put
        t0 = time.monotonic()
        for n, idx in enumerate(order):
            name, concrete, p, cat, layer = plan[idx]
            due = t0 + duration * n / len(plan)
            now = time.monotonic()
            if due > now:
                time.sleep(due - now)
            if now - t0 > 2 * duration + 10:     # bounded in time whatever the router does
                break
            pubs[concrete].put(p)
            s = sent.setdefault(name, {"schema": 0, "service": 0})
            s[layer] += 1
            cats[cat] = cats.get(cat, 0) + 1
        time.sleep(1.0)   # drain before closing
        for pub in pubs.values():
            pub.undeclare()
    finally:
        session.close()
    total = sum(v["schema"] + v["service"] for v in sent.values())
    return {"endpoint": endpoint, "sent": total, "by_key": sent, "by_category": cats,
            "wall_s": time.monotonic() - wall0, "seed": seed}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m ballplate.lab.faults",
                                 description="Fault tooling. flood: malformed messages on every key (loopback).")
    sub = ap.add_subparsers(dest="cmd", required=True)
    fp = sub.add_parser("flood", help="publish malformed / out-of-range messages on every key of a key table")
    fp.add_argument("--connect", required=True, help="router endpoint, tcp/127.0.0.1:PORT (loopback only)")
    fp.add_argument("--keys", required=True, help="`ballplate keys --json` output (file, or - for stdin)")
    fp.add_argument("--count", type=int, default=12000)
    fp.add_argument("--duration", type=float, default=4.0, help="wall s to spread the messages over")
    fp.add_argument("--seed", type=int, default=0)
    fp.add_argument("--out", help="write the summary JSON here (default: stdout)")
    args = ap.parse_args(argv)
    try:
        text = sys.stdin.read() if args.keys == "-" else Path(args.keys).read_text()
        table = json.loads(text)
        if isinstance(table, dict):
            table = table.get("keys", [])
        summary = flood(args.connect, table, count=args.count, duration=args.duration, seed=args.seed)
    except (OSError, ValueError) as exc:
        sys.stderr.write(f"flood: error: {exc}\n")
        return 2
    text = json.dumps(summary, indent=1)
    if args.out:
        Path(args.out).write_text(text + "\n")
    else:
        print(text)
    return 0
