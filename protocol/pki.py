"""Fleet identities: a fleet CA and one Ed25519 certificate per process id.

One Ed25519 key per identity serves both mutual TLS on the Zenoh mesh (rustls in
eclipse-zenoh 1.10 accepts Ed25519 certificates: ``tests/test_security_pki.py``) and the
signatures on commands and acknowledgements (:mod:`protocol.auth`).

A certificate's subject is ``CN=<id>, OU=<role>`` (role one of :data:`ROLES`),
its SAN ``DNS:<id>``; it is issued directly by the fleet CA. Directory layout
(``pfleet keys``, deploy/README.md)::

    ca.pem  ca.key            the fleet CA (ca.key stays on the base station)
    <id>.pem  <id>.key        one per process id (keys 0600)
    <id>.mavlink.key          MAVLink 2 signing key of vehicle <id> (agents and targets)
"""

from __future__ import annotations

import datetime as dt
import hashlib
import json
import os
import secrets
from dataclasses import dataclass
from pathlib import Path

from cryptography import x509
from cryptography.exceptions import InvalidSignature
from cryptography.hazmat.primitives import serialization
from cryptography.hazmat.primitives.asymmetric import ed25519
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

from ._check import ident
from .errors import MessageError

#: Roles an identity may have: a process's role on the mesh, or ``observer`` (a process
#: that only listens, e.g. loopback's simulated DoA receivers; it may publish nothing).
ROLES = ("agent", "target", "base", "tool", "observer")
#: Roles whose identities get a MAVLink 2 signing key (they drive a vehicle).
VEHICLE_ROLES = ("agent", "target")
#: The fleet roster ({id: role}) beside the certificates: the ACL generator's input.
ROSTER_FILE = "roster.json"
CA_DAYS = 3650
CERT_DAYS = 825


class PkiError(ValueError):
    """A bad key directory, identity or certificate (the message says which)."""


@dataclass(frozen=True)
class Identity:
    """A verified fleet identity: id (= certificate CN), role and public key."""

    id: str
    role: str
    public_key: ed25519.Ed25519PublicKey
    not_after: dt.datetime
    fingerprint: str  # sha256 of the certificate DER, hex


@dataclass(frozen=True)
class Credentials:
    """What a process holds: its certificate (DER), its private key and the fleet CA."""

    identity: Identity
    cert_der: bytes
    private_key: ed25519.Ed25519PrivateKey
    ca: x509.Certificate


def _check_identity(name: str, id_: str, role: str) -> None:
    """PkiError unless ``id_`` is a key-expression chunk and ``role`` one of ROLES."""
    try:
        ident(name, id_)
    except MessageError as e:
        raise PkiError(str(e)) from None
    if role not in ROLES:
        raise PkiError(f"role: expected one of {ROLES}, got {role!r}")


def _now() -> dt.datetime:
    return dt.datetime.now(dt.UTC)


def _write_private(path: Path, data: bytes) -> None:
    """Write ``data`` to ``path`` readable by its owner only (0600 from the start)."""
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    with os.fdopen(fd, "wb") as f:
        f.write(data)


def _key_pem(key: ed25519.Ed25519PrivateKey) -> bytes:
    return key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                             serialization.NoEncryption())


def init_ca(directory: Path | str, name: str = "pfleet fleet CA", days: int = CA_DAYS) -> Path:
    """Create a fleet CA in ``directory`` (ca.pem, ca.key 0600); refuses to overwrite."""
    d = Path(directory)
    d.mkdir(parents=True, exist_ok=True, mode=0o700)
    if (d / "ca.key").exists() or (d / "ca.pem").exists():
        raise PkiError(f"{d}: a fleet CA already exists (ca.pem / ca.key)")
    key = ed25519.Ed25519PrivateKey.generate()
    subject = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, name)])
    now = _now()
    cert = (x509.CertificateBuilder().subject_name(subject).issuer_name(subject)
            .public_key(key.public_key()).serial_number(x509.random_serial_number())
            .not_valid_before(now - dt.timedelta(minutes=5))
            .not_valid_after(now + dt.timedelta(days=days))
            .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
            .add_extension(x509.KeyUsage(False, False, False, False, False, True, True, False,
                                         False), critical=True)
            .sign(key, None))
    _write_private(d / "ca.key", _key_pem(key))
    (d / "ca.pem").write_bytes(cert.public_bytes(serialization.Encoding.PEM))
    return d / "ca.pem"


def load_ca(directory: Path | str) -> tuple[x509.Certificate, ed25519.Ed25519PrivateKey | None]:
    """The CA certificate of ``directory`` and its key (None when ca.key is absent)."""
    d = Path(directory)
    try:
        ca = x509.load_pem_x509_certificate((d / "ca.pem").read_bytes())
    except (OSError, ValueError) as e:
        raise PkiError(f"{d}: no usable ca.pem ({e}); run `pfleet keys init` first") from e
    key = None
    if (d / "ca.key").exists():
        k = serialization.load_pem_private_key((d / "ca.key").read_bytes(), None)
        if not isinstance(k, ed25519.Ed25519PrivateKey):
            raise PkiError(f"{d}/ca.key: not an Ed25519 key")
        key = k
    return ca, key


def issue(directory: Path | str, id_: str, role: str, days: int = CERT_DAYS) -> list[Path]:
    """Issue ``<id>.pem`` / ``<id>.key`` (and ``<id>.mavlink.key`` for vehicles); paths."""
    _check_identity("id", id_, role)
    d = Path(directory)
    ca, ca_key = load_ca(d)
    if ca_key is None:
        raise PkiError(f"{d}: ca.key is not here; issue identities where the CA key is")
    if (d / f"{id_}.key").exists() or (d / f"{id_}.pem").exists():
        raise PkiError(f"{d}: identity {id_!r} already exists (revoke: delete it, re-issue)")
    key = ed25519.Ed25519PrivateKey.generate()
    now = _now()
    cert = (x509.CertificateBuilder()
            .subject_name(x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, id_),
                                     x509.NameAttribute(NameOID.ORGANIZATIONAL_UNIT_NAME, role)]))
            .issuer_name(ca.subject).public_key(key.public_key())
            .serial_number(x509.random_serial_number())
            .not_valid_before(now - dt.timedelta(minutes=5))
            .not_valid_after(min(now + dt.timedelta(days=days), ca.not_valid_after_utc))
            .add_extension(x509.SubjectAlternativeName([x509.DNSName(id_)]), critical=False)
            .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
            .add_extension(x509.ExtendedKeyUsage([ExtendedKeyUsageOID.SERVER_AUTH,
                                                  ExtendedKeyUsageOID.CLIENT_AUTH]),
                           critical=False)
            .sign(ca_key, None))
    _write_private(d / f"{id_}.key", _key_pem(key))
    (d / f"{id_}.pem").write_bytes(cert.public_bytes(serialization.Encoding.PEM))
    out = [d / f"{id_}.pem", d / f"{id_}.key"]
    if role in VEHICLE_ROLES:
        _write_private(d / f"{id_}.mavlink.key", secrets.token_hex(32).encode() + b"\n")
        out.append(d / f"{id_}.mavlink.key")
    write_roster(d)
    return [*out, d / ROSTER_FILE]


def write_roster(directory: Path | str) -> Path:
    """(Re)write ``roster.json`` ({id: role}) from the certificates in ``directory``."""
    d = Path(directory)
    path = d / ROSTER_FILE
    path.write_text(json.dumps(roster(d), indent=1, sort_keys=True) + "\n")
    return path


def identity_of(cert: x509.Certificate, ca: x509.Certificate,
                now: dt.datetime | None = None) -> Identity:
    """Verify that ``cert`` is a valid fleet identity issued by ``ca``; its Identity."""
    try:
        cert.verify_directly_issued_by(ca)
    except (ValueError, TypeError, InvalidSignature) as e:
        raise PkiError(f"certificate not issued by the fleet CA: {e}") from None
    now = now or _now()
    if not cert.not_valid_before_utc <= now <= cert.not_valid_after_utc:
        raise PkiError("certificate expired or not yet valid")
    cns = cert.subject.get_attributes_for_oid(NameOID.COMMON_NAME)
    ous = cert.subject.get_attributes_for_oid(NameOID.ORGANIZATIONAL_UNIT_NAME)
    if len(cns) != 1 or len(ous) != 1:
        raise PkiError("certificate subject must have one CN (id) and one OU (role)")
    cn, role = str(cns[0].value), str(ous[0].value)
    _check_identity("certificate CN", cn, role)
    key = cert.public_key()
    if not isinstance(key, ed25519.Ed25519PublicKey):
        raise PkiError("certificate key is not Ed25519")
    der = cert.public_bytes(serialization.Encoding.DER)
    return Identity(cn, role, key, cert.not_valid_after_utc, hashlib.sha256(der).hexdigest())


class Verifier:
    """Verifies DER certificates against the fleet CA, caching the verified ones."""

    def __init__(self, ca: x509.Certificate, cache_size: int = 256) -> None:
        self.ca = ca
        self._cache: dict[bytes, Identity] = {}
        self._cache_size = cache_size

    def identity(self, der: bytes) -> Identity:
        """The Identity in certificate ``der`` (PkiError if it is not a valid fleet one)."""
        digest = hashlib.sha256(der).digest()
        ident_ = self._cache.get(digest)
        if ident_ is not None and ident_.not_after >= _now():
            return ident_
        try:
            cert = x509.load_der_x509_certificate(der)
        except ValueError as e:
            raise PkiError(f"not a DER certificate: {e!s:.80}") from None
        ident_ = identity_of(cert, self.ca)
        if len(self._cache) >= self._cache_size:
            self._cache.pop(next(iter(self._cache)))
        self._cache[digest] = ident_
        return ident_


def load_credentials(ca_file: Path | str, cert_file: Path | str,
                     key_file: Path | str) -> Credentials:
    """Load and check a process's credentials (its cert must be a valid fleet identity)."""
    try:
        ca = x509.load_pem_x509_certificate(Path(ca_file).read_bytes())
        cert = x509.load_pem_x509_certificate(Path(cert_file).read_bytes())
        key = serialization.load_pem_private_key(Path(key_file).read_bytes(), None)
    except (OSError, ValueError) as e:
        raise PkiError(f"cannot load credentials: {e}") from e
    if not isinstance(key, ed25519.Ed25519PrivateKey):
        raise PkiError(f"{key_file}: not an Ed25519 private key")
    ident_ = identity_of(cert, ca)
    if key.public_key().public_bytes_raw() != ident_.public_key.public_bytes_raw():
        raise PkiError(f"{key_file} does not match {cert_file}")
    return Credentials(ident_, cert.public_bytes(serialization.Encoding.DER), key, ca)


def credentials_in(directory: Path | str, id_: str) -> Credentials:
    """The credentials of ``id_`` in a ``pfleet keys`` directory."""
    d = Path(directory)
    return load_credentials(d / "ca.pem", d / f"{id_}.pem", d / f"{id_}.key")


def list_identities(directory: Path | str) -> list[Identity]:
    """Every valid identity certificate in ``directory``, by id (invalid ones raise)."""
    d = Path(directory)
    ca, _ = load_ca(d)
    out = []
    for p in sorted(d.glob("*.pem")):
        if p.name == "ca.pem":
            continue
        try:
            out.append(identity_of(x509.load_pem_x509_certificate(p.read_bytes()), ca))
        except (ValueError, PkiError) as e:
            raise PkiError(f"{p}: {e}") from e
    return out


def roster(directory: Path | str) -> dict[str, str]:
    """``{id: role}`` of the identities in ``directory`` (the ACL generator's input)."""
    return {i.id: i.role for i in list_identities(directory)}
