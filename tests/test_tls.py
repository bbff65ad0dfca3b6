"""Least privilege and encryption (issue #15 item 7), by effect.

* ``ballplate secure init``: a CA and one certificate + key per identity, every file 0600, idempotent, refuses
  to overwrite what it did not issue without ``--force``;
* a real robot process (kinematic driver, realtime, rendering its 50 Hz stereo pair) behind a router with
  mutual TLS and the generated ingress + egress ACL: a session holding the servo's certificate subscribes to
  everything and receives joint states but not one image while the high level's certificate receives them;
* every byte of those links, captured through ``ballplate.lab.delay_proxy``, holds no private key, no
  certificate and no key name in clear; the control (the same capture of a plain TCP link) does show them;
* a router config with mutual TLS refuses a plain tcp/ endpoint beside it.
(A client without a certificate, with one of another CA, or with another identity's key cannot connect:
tests/test_access_control.py.)
"""
from __future__ import annotations

import json
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
from cryptography.hazmat.primitives import serialization

from ballplate import pki, security
from ballplate.lab.delay_proxy import DelayProxy
from ballplate.launcher import ChildSpec, Stack
from ballplate.router import ConfigError, RouterConfig, _refuse_plain_beside_mtls
from ballplate_common import keys
from ballplate_runtime.bus import BusConfig, Node, open_router

from .conftest import free_port

WAIT = 60.0      # s: upper bound for conditions awaited (never asserted as a timing)


def cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "ballplate.cli", *args], capture_output=True, text=True, timeout=120)


def test_secure_init_writes_private_files_once_and_refuses_foreign_ones(tmp_path):
    d = tmp_path / "certs"
    r = cli("secure", "init", str(d))
    assert r.returncode == 0, r.stderr
    names = ("router", *security.DEFAULT_IDENTITIES)
    assert sorted(f.name for f in d.iterdir()) == sorted(
        ["ca.pem", "ca.key", "router.json5"] + [f"{n}.{x}" for n in names for x in ("pem", "key")])
    assert d.stat().st_mode & 0o777 == 0o700
    for f in d.iterdir():
        assert f.stat().st_mode & 0o777 == 0o600, f
    # each certificate names its identity (the ACL subject) and chains to the CA
    from cryptography import x509
    ca = x509.load_pem_x509_certificate((d / "ca.pem").read_bytes())
    for n in names:
        cert = x509.load_pem_x509_certificate((d / f"{n}.pem").read_bytes())
        cert.verify_directly_issued_by(ca)
        assert pki.common_name(cert) == n
    before = {f.name: f.read_bytes() for f in d.glob("*.pem")} | {f.name: f.read_bytes() for f in d.glob("*.key")}
    r = cli("secure", "init", str(d))                  # idempotent: nothing replaced
    assert r.returncode == 0 and "kept" in r.stdout, r.stdout + r.stderr
    assert before == {f.name: f.read_bytes() for f in (*d.glob("*.pem"), *d.glob("*.key"))}
    (d / "faults.pem").unlink()
    (d / "faults.key").unlink()
    r = cli("secure", "init", str(d))                  # a missing identity is added, signed by the same CA
    assert r.returncode == 0, r.stderr
    x509.load_pem_x509_certificate((d / "faults.pem").read_bytes()).verify_directly_issued_by(ca)
    assert (d / "servo.pem").read_bytes() == before["servo.pem"]
    other = pki.init(tmp_path / "other", ["servo"])
    (d / "servo.pem").write_bytes(other.cert("servo").read_bytes())
    r = cli("secure", "init", str(d))                  # a certificate it did not issue: refused, one line
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1, r.stderr
    assert "not issued by" in r.stderr and "--force" in r.stderr
    r = cli("secure", "init", str(d), "--force")
    assert r.returncode == 0, r.stderr
    assert (d / "ca.pem").read_bytes() != before["ca.pem"]        # a new CA: every old certificate is dead
    r = cli("secure", "init", str(tmp_path / "x"), "--listen", "tcp/0.0.0.0:7447")
    assert r.returncode == 2 and "TLS endpoint" in r.stderr


def test_a_secured_router_config_refuses_a_plain_endpoint(tmp_path):
    st = security.write_secure_config(tmp_path)
    with pytest.raises(ConfigError, match="plain endpoint tcp/0.0.0.0:7447"):
        _refuse_plain_beside_mtls(RouterConfig(listen=["tcp/0.0.0.0:7447"], zenoh_config=str(st.router_config_file)))
    _refuse_plain_beside_mtls(RouterConfig(listen=["tls/0.0.0.0:7447"], zenoh_config=str(st.router_config_file)))


class Capture:
    """Every byte a DelayProxy forwards, both directions."""

    def __init__(self):
        self.lock = threading.Lock()
        self.chunks: list[bytes] = []

    def __call__(self, up: bool, data: bytes) -> None:
        with self.lock:
            self.chunks.append(data)

    def data(self) -> bytes:
        with self.lock:
            return b"".join(self.chunks)


def secret_material(d: Path, names) -> dict[str, bytes]:
    """What must never cross the link: each private key (PEM text, PKCS8 DER, the raw scalar) and each
    certificate's DER (TLS 1.3 encrypts the certificates too, so even the identities stay private)."""
    out = {}
    for n in names:
        key = serialization.load_pem_private_key((d / f"{n}.key").read_bytes(), password=None)
        out[f"{n}.key pem"] = (d / f"{n}.key").read_bytes().split(b"\n")[1]
        out[f"{n}.key der"] = key.private_bytes(serialization.Encoding.DER, serialization.PrivateFormat.PKCS8,
                                                serialization.NoEncryption())
        out[f"{n}.key scalar"] = key.private_numbers().private_value.to_bytes(32, "big")
        from cryptography import x509
        out[f"{n}.pem der"] = x509.load_pem_x509_certificate((d / f"{n}.pem").read_bytes()).public_bytes(
            serialization.Encoding.DER)
    return out


CLEAR_NAMES = (b"ballplate/", b"robot/camera/stereo", b"robot/joint_state", b"StereoImagePair", b"JointState")


@pytest.mark.e2e
def test_servo_certificate_receives_no_image_and_the_link_shows_nothing(tmp_path):
    run_dir = tmp_path / "run"
    sec = security.write_secure_config(run_dir / "secure")
    port = free_port()
    cap = Capture()
    proxy = DelayProxy(("127.0.0.1", 0), ("127.0.0.1", port), delay_ms=0.0, tap=cap).start_in_thread()
    via_proxy = f"tls/127.0.0.1:{proxy.port}"     # the router's certificate names 127.0.0.1: verified as dialled
    children = [ChildSpec("robot", {"driver": "kinematic", "clock": "realtime", "out_dir": str(run_dir)})]
    # the robot's whole link (handshake, images, joint states) crosses the proxy
    stack = Stack(run_dir, children, listen=f"tls/127.0.0.1:{port}", secure=sec,
                  env={"BALLPLATE_ZENOH_CONNECT": via_proxy})
    spy = ctl = None
    got: dict[str, int] = {}
    lock = threading.Lock()

    def count(tag: str):
        def on(sample) -> None:
            with lock:
                k = f"{tag}:{str(sample.key_expr).split('/', 1)[1]}"
                got[k] = got.get(k, 0) + 1
                got[f"{tag}:bytes"] = got.get(f"{tag}:bytes", 0) + len(sample.payload)
        return on

    def n(k: str) -> int:
        with lock:
            return got.get(k, 0)
    try:
        stack.open_router()
        spy = Node("spy", BusConfig(connect=[via_proxy], **sec.tls("servo"))).open(timeout=WAIT)
        ctl = Node("control", BusConfig(connect=[via_proxy], **sec.tls("high-level"))).open(timeout=WAIT)
        # the spy asks for everything, the control only for the images (what the high level consumes)
        spy.session.declare_subscriber("ballplate/**", count("spy"))
        spy.session.declare_subscriber(keys.STEREO_IMAGES.key(), count("spy-img"))
        ctl.session.declare_subscriber(keys.STEREO_IMAGES.key(), count("ctl"))
        stack.spawn()
        img, js = keys.STEREO_IMAGES.pattern, keys.JOINT_STATE.pattern
        deadline = time.monotonic() + WAIT
        while time.monotonic() < deadline and not (n(f"ctl:{img}") >= 50 and n(f"spy:{js}") >= 200):
            assert stack.children["robot"].running, stack.children["robot"].tail()
            time.sleep(0.1)
        assert n(f"ctl:{img}") >= 50, got              # images flowed (1 s at 50 Hz) ...
        assert n(f"spy:{js}") >= 200, got              # ... the spy was connected and received what the servo may
        with lock:
            spy_keys = {k.split(":", 1)[1] for k in got if k.startswith("spy") and not k.endswith(":bytes")}
        assert img not in spy_keys and n(f"spy-img:{img}") == 0, got        # ... and not one image
        assert spy_keys <= {keys.JOINT_STATE.pattern, keys.PLATE_SETPOINT.pattern, keys.CLOCK_TICK.pattern,
                            keys.ARM_DESCRIPTION.pattern}, got
    finally:
        for nd in (spy, ctl):
            if nd is not None:
                nd.close()
        stack.stop(("robot",), grace=10.0)
        stack.close_router()
        proxy.stop()
    data = cap.data()
    # the images crossed the proxy twice (robot -> router, router -> control): megabytes, all of it TLS records
    assert got["ctl:bytes"] > 1_000_000 and len(data) > 2 * got["ctl:bytes"], (len(data), got)
    for name in CLEAR_NAMES:
        assert name not in data, name
    for what, secret in secret_material(sec.directory, ("router", "robot", "servo", "high-level", "ca")).items():
        assert secret not in data, what


def test_control_a_plain_link_shows_key_names_and_payloads(tmp_path):
    """The capture can see a breach: over plain TCP the same proxy sees key names and message tags."""
    port = free_port()
    router = open_router([f"tcp/127.0.0.1:{port}"])
    cap = Capture()
    proxy = DelayProxy(("127.0.0.1", 0), ("127.0.0.1", port), delay_ms=0.0, tap=cap).start_in_thread()
    ep = f"tcp/127.0.0.1:{proxy.port}"
    a = b = None
    try:
        a = Node("robot", BusConfig(connect=[ep])).open(timeout=WAIT)
        b = Node("servo", BusConfig(connect=[ep])).open(timeout=WAIT)
        b.subscribe(keys.JOINT_STATE)
        time.sleep(0.3)
        from ballplate_common import messages as m
        pub = a.publisher(keys.JOINT_STATE)
        for i in range(20):
            pub.put(m.JointState(stamp=i * 0.005, seq=i, name=[f"j{j}" for j in range(7)], position=[0.0] * 7,
                                 velocity=[0.0] * 7, effort=[0.0] * 7))
        deadline = time.monotonic() + WAIT
        while b.events.qsize() < 20 and time.monotonic() < deadline:
            time.sleep(0.05)
    finally:
        for nd in (a, b):
            if nd is not None:
                nd.close()
        proxy.stop()
        router.close()
    data = cap.data()
    assert b"ballplate/robot/joint_state" in data and b"JointState" in data


def test_secure_init_json5_is_the_routers_config(tmp_path):
    """The router.json5 of `secure init` opens a router that lets the CA's identities in (the same file the
    compose deployment mounts, with --cert-dir)."""
    d = tmp_path / "c"
    port = free_port()
    assert cli("secure", "init", str(d), "--listen", f"tls/127.0.0.1:{port}").returncode == 0
    cfg = json.loads((d / "router.json5").read_text().split("\n", 2)[2])
    assert cfg["listen"]["endpoints"] == [f"tls/127.0.0.1:{port}"]
    router = open_router([], str(d / "router.json5"))
    try:
        tls = {"tls_ca": str(d / "ca.pem"), "tls_cert": str(d / "servo.pem"), "tls_key": str(d / "servo.key")}
        Node("servo", BusConfig(connect=[f"tls/localhost:{port}"], **tls)).open(timeout=WAIT).close()
    finally:
        router.close()
