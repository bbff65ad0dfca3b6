"""The stack's TLS certificates: one private CA and a certificate + key per identity (``ballplate secure init``).

Every process authenticates to the router by mutual TLS: the router and each service hold a certificate
signed by the stack's CA, whose common name is the identity the router's access control knows
(``cert_common_names`` subjects, :mod:`ballplate.security`). No password exists anywhere.

Layout of the directory (every file 0600, the directory 0700)::

    ca.pem  ca.key                  the CA (ca.key signs; it is needed only to add an identity later)
    <name>.pem  <name>.key          one per identity: router, robot, servo, high-level, launcher, faults, recorder

Keys are ECDSA P-256 (a fast handshake); certificates carry serverAuth and clientAuth, the router's its
host names (``localhost``, ``router``, the compose service name, 127.0.0.1 and any given) as SANs, which
``verify_name_on_connect`` checks against the endpoint a client dials.

:func:`init` is idempotent: an existing, consistent directory is left as it is (identities it lacks are added,
signed by its CA); anything it would have to replace (a certificate of another CA, a key that is not its
certificate's, a router certificate without a requested host name) makes it refuse unless ``force``.
"""
from __future__ import annotations

import datetime as dt
import ipaddress
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterable

from cryptography import x509
from cryptography.exceptions import InvalidSignature
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

ROUTER = "router"
ROUTER_HOSTS = ("localhost", "router", "127.0.0.1")
VALID_DAYS = 825            # the longest validity common TLS stacks accept for a leaf
CA_VALID_DAYS = 3650


class PkiError(ValueError):
    """A certificate directory that cannot be (re)written as asked: one line for the user."""


@dataclass
class Pki:
    """A certificate directory on disk."""

    directory: Path
    names: tuple[str, ...]
    written: list[Path] = field(default_factory=list)     # what this call wrote (empty: all was there)

    @property
    def ca(self) -> Path:
        return self.directory / "ca.pem"

    def cert(self, name: str) -> Path:
        return self.directory / f"{name}.pem"

    def key(self, name: str) -> Path:
        return self.directory / f"{name}.key"


def _write_private(path: Path, data: bytes) -> None:
    tmp = path.with_name(path.name + ".tmp")
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "wb") as f:
        f.write(data)
    os.chmod(tmp, 0o600)
    os.replace(tmp, path)


def _new_key() -> ec.EllipticCurvePrivateKey:
    return ec.generate_private_key(ec.SECP256R1())


def _key_pem(key: ec.EllipticCurvePrivateKey) -> bytes:
    return key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                             serialization.NoEncryption())


def _name(cn: str) -> x509.Name:
    return x509.Name([x509.NameAttribute(NameOID.ORGANIZATION_NAME, "ballplate"),
                      x509.NameAttribute(NameOID.COMMON_NAME, cn)])


def _san(hosts: Iterable[str]) -> x509.SubjectAlternativeName:
    out: list[x509.GeneralName] = []
    for h in hosts:
        try:
            out.append(x509.IPAddress(ipaddress.ip_address(h)))
        except ValueError:
            out.append(x509.DNSName(h))
    return x509.SubjectAlternativeName(out)


def _make_ca(namespace: str) -> tuple[ec.EllipticCurvePrivateKey, x509.Certificate]:
    key = _new_key()
    now = dt.datetime.now(dt.timezone.utc)
    name = _name(f"ballplate CA ({namespace})")
    cert = (x509.CertificateBuilder().subject_name(name).issuer_name(name).public_key(key.public_key())
            .serial_number(x509.random_serial_number())
            .not_valid_before(now - dt.timedelta(minutes=5)).not_valid_after(now + dt.timedelta(days=CA_VALID_DAYS))
            .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
            .add_extension(x509.KeyUsage(digital_signature=False, content_commitment=False, key_encipherment=False,
                                         data_encipherment=False, key_agreement=False, key_cert_sign=True,
                                         crl_sign=True, encipher_only=False, decipher_only=False), critical=True)
            .add_extension(x509.SubjectKeyIdentifier.from_public_key(key.public_key()), critical=False)
            .sign(key, hashes.SHA256()))
    return key, cert


def _make_leaf(name: str, hosts: Iterable[str], ca_key: ec.EllipticCurvePrivateKey, ca_cert: x509.Certificate
               ) -> tuple[ec.EllipticCurvePrivateKey, x509.Certificate]:
    key = _new_key()
    now = dt.datetime.now(dt.timezone.utc)
    cert = (x509.CertificateBuilder().subject_name(_name(name)).issuer_name(ca_cert.subject)
            .public_key(key.public_key()).serial_number(x509.random_serial_number())
            .not_valid_before(now - dt.timedelta(minutes=5)).not_valid_after(now + dt.timedelta(days=VALID_DAYS))
            .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
            .add_extension(x509.KeyUsage(digital_signature=True, content_commitment=False, key_encipherment=False,
                                         data_encipherment=False, key_agreement=False, key_cert_sign=False,
                                         crl_sign=False, encipher_only=False, decipher_only=False), critical=True)
            .add_extension(x509.ExtendedKeyUsage([ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH]),
                           critical=False)
            .add_extension(_san(hosts), critical=False)
            .add_extension(x509.AuthorityKeyIdentifier.from_issuer_public_key(ca_key.public_key()), critical=False)
            .sign(ca_key, hashes.SHA256()))
    return key, cert


def common_name(cert: x509.Certificate) -> str:
    attrs = cert.subject.get_attributes_for_oid(NameOID.COMMON_NAME)
    return str(attrs[0].value) if attrs else ""


def _load_cert(path: Path) -> x509.Certificate:
    try:
        return x509.load_pem_x509_certificate(path.read_bytes())
    except ValueError as exc:
        raise PkiError(f"{path}: not a PEM certificate ({exc}); --force regenerates the directory") from None


def _load_key(path: Path) -> ec.EllipticCurvePrivateKey:
    try:
        key = serialization.load_pem_private_key(path.read_bytes(), password=None)
    except (ValueError, TypeError) as exc:
        raise PkiError(f"{path}: not an unencrypted PEM private key ({exc}); --force regenerates the directory") \
            from None
    if not isinstance(key, ec.EllipticCurvePrivateKey):
        raise PkiError(f"{path}: not an EC key; --force regenerates the directory")
    return key


def _same_key(key: ec.EllipticCurvePrivateKey, cert: x509.Certificate) -> bool:
    pub = serialization.PublicFormat.SubjectPublicKeyInfo
    return (key.public_key().public_bytes(serialization.Encoding.DER, pub)
            == cert.public_key().public_bytes(serialization.Encoding.DER, pub))


def _check_leaf(p: Pki, name: str, hosts: tuple[str, ...], ca_cert: x509.Certificate) -> None:
    """PkiError if ``name``'s existing pair is not one this CA issued for it (with ``hosts``)."""
    cert, key = _load_cert(p.cert(name)), _load_key(p.key(name))
    try:
        cert.verify_directly_issued_by(ca_cert)
    except (ValueError, TypeError, InvalidSignature):
        raise PkiError(f"{p.cert(name)} was not issued by {p.ca}; --force regenerates the directory") from None
    if common_name(cert) != name:
        raise PkiError(f"{p.cert(name)}: common name {common_name(cert)!r}, expected {name!r}; "
                       "--force regenerates the directory")
    if not _same_key(key, cert):
        raise PkiError(f"{p.key(name)} is not the key of {p.cert(name)}; --force regenerates the directory")
    if hosts:
        have = {str(g.value) for g in cert.extensions.get_extension_for_class(x509.SubjectAlternativeName).value}
        missing = [h for h in hosts if h not in have]
        if missing:
            raise PkiError(f"{p.cert(name)} lacks host name(s) {', '.join(missing)}; --force regenerates the "
                           "directory")


def init(directory: str | os.PathLike, names: Iterable[str], *, router_hosts: Iterable[str] = (),
         namespace: str = "ballplate", force: bool = False) -> Pki:
    """Write (or complete) the certificate directory for identities ``names`` (the router's is added).

    ``router_hosts``: host names or addresses clients dial the router by, besides :data:`ROUTER_HOSTS`."""
    d = Path(directory)
    all_names = tuple(dict.fromkeys([ROUTER, *names]))
    hosts = tuple(dict.fromkeys([*ROUTER_HOSTS, *router_hosts]))
    p = Pki(d, all_names)
    if d.exists() and not d.is_dir():
        raise PkiError(f"{d} exists and is not a directory")
    d.mkdir(parents=True, exist_ok=True)
    os.chmod(d, 0o700)
    ca_files = (d / "ca.pem", d / "ca.key")
    leaf_files = [f for n in all_names for f in (p.cert(n), p.key(n))]
    if force:
        for f in (*ca_files, *leaf_files):
            f.unlink(missing_ok=True)
    if all(f.exists() for f in ca_files):
        ca_cert, ca_key = _load_cert(ca_files[0]), _load_key(ca_files[1])
        if not _same_key(ca_key, ca_cert):
            raise PkiError(f"{ca_files[1]} is not the key of {ca_files[0]}; --force regenerates the directory")
    elif any(f.exists() for f in (*ca_files, *leaf_files)):
        have = [f.name for f in (*ca_files, *leaf_files) if f.exists()]
        raise PkiError(f"{d} holds {', '.join(have[:3])}{' ...' if len(have) > 3 else ''} but no complete CA "
                       "(ca.pem + ca.key); refusing to overwrite: --force regenerates the directory")
    else:
        ca_key, ca_cert = _make_ca(namespace)
        _write_private(ca_files[1], _key_pem(ca_key))
        _write_private(ca_files[0], ca_cert.public_bytes(serialization.Encoding.PEM))
        p.written += list(ca_files)
    for n in all_names:
        cert_f, key_f = p.cert(n), p.key(n)
        if cert_f.exists() or key_f.exists():
            if not (cert_f.exists() and key_f.exists()):
                raise PkiError(f"{d}: {n} has only one of {cert_f.name}, {key_f.name}; --force regenerates the "
                               "directory")
            _check_leaf(p, n, hosts if n == ROUTER else (), ca_cert)
            continue
        key, cert = _make_leaf(n, hosts if n == ROUTER else (n,), ca_key, ca_cert)
        _write_private(key_f, _key_pem(key))
        _write_private(cert_f, cert.public_bytes(serialization.Encoding.PEM))
        p.written += [key_f, cert_f]
    return p
