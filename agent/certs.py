"""The fleet's certificate authority: one CA, one certificate per robot and one for the ground station.

Zenoh's mTLS (rustls) checks that a peer's certificate chains to the fleet CA; the access control
rules then match the certificate's common name, which is the robot or ground station id. Keys are
ECDSA P-256, written as unencrypted PKCS#8 PEM readable by the owner only: a drone has to start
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


def _imports():
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes, serialization
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

    return x509, hashes, serialization, ec, ExtendedKeyUsageOID, NameOID


def _write_key(path: Path, key) -> None:
    _, _, serialization, _, _, _ = _imports()
    data = key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                             serialization.NoEncryption())
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "wb") as fh:
        fh.write(data)


def _write_cert(path: Path, cert) -> None:
    _, _, serialization, _, _, _ = _imports()
    path.write_bytes(cert.public_bytes(serialization.Encoding.PEM))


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


def init(folder: str | Path, fleet: str, robots: Iterable[str], ground_station: str,
         hosts: Iterable[str] = (), days: int = 825, force: bool = False) -> list[Path]:
    """Create the CA (unless it exists) and a certificate for every robot and the ground station."""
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
        return [issue(folder, n, hosts, days)[0] for n in names]
    except OSError as exc:
        raise FleetError(f"cannot write certificates in {folder}: {exc}") from None
    except ValueError as exc:
        raise FleetError(f"cannot use the CA in {folder}: {exc}") from None
