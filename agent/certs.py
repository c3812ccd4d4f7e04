"""The fleet's certificate authority: one CA, and for every robot and the ground station a TLS
certificate and a message-signing certificate.

Zenoh's mTLS (rustls) checks that a peer's certificate chains to the fleet CA; the access control
rules then match the certificate's common name, which is the robot or ground station id. TLS keys
are ECDSA P-256.

The signing files (`<id>.sign.pem`, `<id>.sign.key`) say who sent each message (agent.signing):
two certificates of the same subject, an Ed25519 key (signatures) and an X25519 key (the pairwise
keys of the per-receiver message tags), both signed by the fleet CA. Every node reads every
node's `.sign.pem` and only its own `.sign.key`.

Private keys are unencrypted PKCS#8 PEM readable by the owner only (0600): a drone has to start
unattended, so the key's protection is the file system of its companion computer.
"""

from __future__ import annotations

import datetime
import ipaddress
import os
from collections.abc import Iterable
from pathlib import Path

from fleet.errors import FleetError

CA_CERT = "ca.pem"
CA_KEY = "ca.key"


def cert_paths(folder: str | Path, name: str) -> tuple[Path, Path]:
    """Where the certificate and key of `name` live inside a certificate folder."""
    folder = Path(folder)
    return folder / f"{name}.pem", folder / f"{name}.key"


def sign_paths(folder: str | Path, name: str) -> tuple[Path, Path]:
    """Where the signing certificates and keys of `name` live inside a certificate folder."""
    folder = Path(folder)
    return folder / f"{name}.sign.pem", folder / f"{name}.sign.key"


def _imports():
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes, serialization
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

    return x509, hashes, serialization, ec, ExtendedKeyUsageOID, NameOID


def _write_key(path: Path, *keys) -> None:
    _, _, serialization, _, _, _ = _imports()
    data = b"".join(k.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                                    serialization.NoEncryption()) for k in keys)
    try:  # a key re-issued over an older file that was left readable by others
        path.unlink()
    except FileNotFoundError:
        pass
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    with os.fdopen(fd, "wb") as fh:
        fh.write(data)


def _write_cert(path: Path, *certs) -> None:
    _, _, serialization, _, _, _ = _imports()
    path.write_bytes(b"".join(c.public_bytes(serialization.Encoding.PEM) for c in certs))


def _load_ca(folder: Path):
    x509, _, serialization, _, _, _ = _imports()
    cert = x509.load_pem_x509_certificate((folder / CA_CERT).read_bytes())
    key = serialization.load_pem_private_key((folder / CA_KEY).read_bytes(), password=None)
    return cert, key


def _new_ca(folder: Path, fleet: str, days: int):
    x509, hashes, _, ec, _, NameOID = _imports()
    key = ec.generate_private_key(ec.SECP256R1())
    name = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, f"fleet {fleet} CA")])
    now = datetime.datetime.now(datetime.UTC)
    cert = (x509.CertificateBuilder().subject_name(name).issuer_name(name).public_key(key.public_key())
            .serial_number(x509.random_serial_number())
            .not_valid_before(now - datetime.timedelta(minutes=5))
            .not_valid_after(now + datetime.timedelta(days=days))
            .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
            .add_extension(x509.KeyUsage(digital_signature=True, key_cert_sign=True, crl_sign=True,
                                         content_commitment=False, key_encipherment=False,
                                         data_encipherment=False, key_agreement=False,
                                         encipher_only=False, decipher_only=False), critical=True)
            .add_extension(x509.SubjectKeyIdentifier.from_public_key(key.public_key()), critical=False)
            .sign(key, hashes.SHA256()))
    _write_key(folder / CA_KEY, key)
    _write_cert(folder / CA_CERT, cert)
    return cert, key


def issue(folder: str | Path, name: str, hosts: Iterable[str] = (), days: int = 825) -> tuple[Path, Path]:
    """Issue (or re-issue) the certificate of `name` (its common name) signed by the folder's CA.

    The subject alternative names are `localhost`, 127.0.0.1, `name` itself and `hosts` (DNS names
    or IP addresses), because rustls verifies the address a peer dialled against them.
    """
    x509, hashes, _, ec, ExtendedKeyUsageOID, NameOID = _imports()
    folder = Path(folder)
    ca_cert, ca_key = _load_ca(folder)
    key = ec.generate_private_key(ec.SECP256R1())
    sans: list = []
    for host in ["localhost", "127.0.0.1", name, *hosts]:
        try:
            sans.append(x509.IPAddress(ipaddress.ip_address(host)))
        except ValueError:
            sans.append(x509.DNSName(host))
    now = datetime.datetime.now(datetime.UTC)
    cert = (x509.CertificateBuilder()
            .subject_name(x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, name)]))
            .issuer_name(ca_cert.subject).public_key(key.public_key())
            .serial_number(x509.random_serial_number())
            .not_valid_before(now - datetime.timedelta(minutes=5))
            .not_valid_after(now + datetime.timedelta(days=days))
            .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
            .add_extension(x509.KeyUsage(digital_signature=True, key_cert_sign=False, crl_sign=False,
                                         content_commitment=False, key_encipherment=False,
                                         data_encipherment=False, key_agreement=True,
                                         encipher_only=False, decipher_only=False), critical=True)
            .add_extension(x509.ExtendedKeyUsage([ExtendedKeyUsageOID.SERVER_AUTH,
                                                  ExtendedKeyUsageOID.CLIENT_AUTH]), critical=False)
            .add_extension(x509.SubjectAlternativeName(list(dict.fromkeys(sans))), critical=False)
            .add_extension(x509.AuthorityKeyIdentifier.from_issuer_public_key(ca_key.public_key()), critical=False)
            .sign(ca_key, hashes.SHA256()))
    cert_path, key_path = cert_paths(folder, name)
    _write_key(key_path, key)
    _write_cert(cert_path, cert)
    return cert_path, key_path


def _no_usage(**on) -> dict:
    flags = dict.fromkeys(("digital_signature", "content_commitment", "key_encipherment", "data_encipherment",
                           "key_agreement", "key_cert_sign", "crl_sign", "encipher_only", "decipher_only"), False)
    return flags | on


def issue_signing(folder: str | Path, name: str, days: int = 825) -> tuple[Path, Path]:
    """Issue (or re-issue) the signing certificates of `name` (its subject's common name): an
    Ed25519 one (key usage: digital signature) and an X25519 one (key agreement), both signed by
    the folder's CA, in `<name>.sign.pem`; the two private keys in `<name>.sign.key` (mode 0600)."""
    x509, hashes, _, _, _, NameOID = _imports()
    from cryptography.hazmat.primitives.asymmetric import ed25519, x25519

    folder = Path(folder)
    ca_cert, ca_key = _load_ca(folder)
    now = datetime.datetime.now(datetime.UTC)
    subject = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, name)])
    sign_key, kx_key = ed25519.Ed25519PrivateKey.generate(), x25519.X25519PrivateKey.generate()
    certs = []
    for key, usage in ((sign_key, _no_usage(digital_signature=True)), (kx_key, _no_usage(key_agreement=True))):
        certs.append(x509.CertificateBuilder().subject_name(subject).issuer_name(ca_cert.subject)
                     .public_key(key.public_key()).serial_number(x509.random_serial_number())
                     .not_valid_before(now - datetime.timedelta(minutes=5))
                     .not_valid_after(now + datetime.timedelta(days=days))
                     .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
                     .add_extension(x509.KeyUsage(**usage), critical=True)
                     .add_extension(x509.AuthorityKeyIdentifier.from_issuer_public_key(ca_key.public_key()),
                                    critical=False)
                     .sign(ca_key, hashes.SHA256()))
    cert_path, key_path = sign_paths(folder, name)
    _write_key(key_path, sign_key, kx_key)
    _write_cert(cert_path, *certs)
    return cert_path, key_path


def init(folder: str | Path, fleet: str, robots: Iterable[str], ground_station: str,
         hosts: Iterable[str] = (), days: int = 825, force: bool = False) -> list[Path]:
    """Create the CA (unless it exists) and, for every robot and the ground station, a TLS
    certificate and the signing certificates (issue_signing)."""
    from agent.config import check_id

    folder = Path(folder)
    names = [check_id(r, "robot id") for r in robots] + [check_id(ground_station, "ground station id")]
    if len(set(names)) != len(names):
        raise FleetError("robot and ground station ids must all differ (each is a certificate's common name)")
    try:
        folder.mkdir(parents=True, exist_ok=True)
        if (folder / CA_CERT).exists() and not force:
            _load_ca(folder)
        else:
            _new_ca(folder, fleet, days)
        hosts = list(hosts)
        written = []
        for n in names:
            written.append(issue(folder, n, hosts, days)[0])
            issue_signing(folder, n, days)
        return written
    except OSError as exc:
        raise FleetError(f"cannot write certificates in {folder}: {exc}") from None
    except ValueError as exc:
        raise FleetError(f"cannot use the CA in {folder}: {exc}") from None
