"""Who sent a Zenoh message: signatures and per-receiver tags in the sample attachment.

(The MAVLink 2 signing of the autopilot link is agent/autopilot/signing.py; this is the fleet's
own traffic.) On when the fleet config has `certs:` (and `signing` is not false). Every node
loads, at start, the signing certificates of every node of the fleet (`<id>.sign.pem`, made by
`fleet certs init`), checks each against the fleet CA once, and keeps subject -> public keys;
its own private keys (`<id>.sign.key`) must be readable by their owner only.

Every publication carries, in its attachment, the sender's id and one of:

- `S`, an Ed25519 signature over the (canonical) key expression and the payload. For what the
  ground station publishes (goal sets, commands), re-plans and query replies: rare messages, and
  a goal set's signature must convince third parties (a re-plan carries its base's signature
  along, so that no robot can send the fleet to goals the ground station never gave).
- `V` / `A`, message tags: for every receiver (`V`, in fleet order, the ground station last) or
  for the one it is addressed to (`A`), a 128-bit keyed BLAKE2b of a digest of the sender id, the
  key and the payload, keyed with the pair's key: HKDF of the X25519 agreement of the two nodes'
  certified keys. Only the two nodes of a pair know their key, so a tag proves the sender to its
  receiver as a signature would (it does not convince a third node, which needs no convincing).
  Checking one costs a few microseconds where an Ed25519 verification costs ~60-100 us; a round
  of ten agents receives nine messages per exchange per agent, on two cores.

The canonical key is the key expression without the `to/<robot>/` routing segment (one message
is put once per neighbour; the receiver checks that segment itself). Receivers check the named
sender against the sender the key names (the robot segment; the ground station for `gs/*`)
before the tag or signature, and drop what fails, counted by reason: `unsigned`,
`bad_signature`, `wrong_signer`, `bad_base_signature`.
"""

from __future__ import annotations

import datetime
import hashlib
import math
import os
import re
import stat
import struct
from pathlib import Path

from agent.certs import CA_CERT, sign_paths
from agent.config import ConfigError, FleetConfig, coordinates_error
from fleet import wire

MAGIC = b"F1"
TAG = 16  # bytes of a message tag
SIG = 64  # bytes of an Ed25519 signature
_SIG_CONTEXT = b"fleet-sig-v1\0"
_MAC_CONTEXT = b"fleet-mac-v1\0"
_TO = re.compile(r"^(fleet/[^/]+/[^/]+)/to/[^/]+(/mission/.*)$")
_ASSIGNMENT = re.compile(r"^fleet/[^/]+/[^/]+/assignment/([^/]+)$")
# Keys whose messages carry a signature (S) rather than tags: the ground station's, re-plans, replies.
_SIGNED_KINDS = ("goals", "command", "replan")


class SignatureError(wire.WireError):
    """A message whose sender cannot be verified; `reason` is its counter name."""


def enabled(cfg: FleetConfig) -> bool:
    return cfg.certs is not None and cfg.signing


def canonical(key: str) -> str:
    """The key a message is signed under: without the `to/<robot>/` routing segment."""
    m = _TO.match(key)
    return key if m is None else m.group(1) + m.group(2)


def sender_of(cfg: FleetConfig, key: str) -> str:
    """The node a key says sent its message (WireError when the key is not the fleet's)."""
    m = _ASSIGNMENT.match(key)
    if m is not None:
        return m.group(1)
    k = wire.parse_key(key)
    return cfg.ground_station if k.kind in ("goals", "command") else k.robot


def _pem_blocks(data: bytes) -> list[bytes]:
    return [b"-----BEGIN" + part for part in data.split(b"-----BEGIN")[1:]]


class Keyring:
    """This node's signing keys and the public keys of every node of the fleet."""

    def __init__(self, cfg: FleetConfig, node: str):
        from cryptography import x509
        from cryptography.hazmat.primitives import hashes, serialization
        from cryptography.hazmat.primitives.asymmetric import ed25519, x25519
        from cryptography.hazmat.primitives.kdf.hkdf import HKDF
        from cryptography.x509.oid import NameOID

        folder = cfg.certs
        self.node = node
        self.fleet = cfg.fleet
        self.ground_station = cfg.ground_station
        self.order = list(cfg.robot_ids) + [cfg.ground_station]  # the slots of a V attachment
        self.index = {n: i for i, n in enumerate(self.order)}
        ca_path = folder / CA_CERT
        try:
            ca = x509.load_pem_x509_certificate(ca_path.read_bytes())
        except (OSError, ValueError) as exc:
            raise ConfigError(f"cannot read the fleet CA {ca_path}: {getattr(exc, 'strerror', None) or exc}: "
                              "create it with `fleet certs init`") from None
        now = datetime.datetime.now(datetime.UTC)
        self.verify_keys: dict[str, ed25519.Ed25519PublicKey] = {}
        kx_keys: dict[str, x25519.X25519PublicKey] = {}
        missing = []
        for n in self.order:
            path = sign_paths(folder, n)[0]
            try:
                certs = x509.load_pem_x509_certificates(path.read_bytes())
            except FileNotFoundError:
                missing.append(n)
                continue
            except (OSError, ValueError) as exc:
                raise ConfigError(f"cannot read the signing certificates {path}: {exc}") from None
            for cert in certs:
                try:  # checked once here: the chain to the fleet CA, dates, subject
                    cert.verify_directly_issued_by(ca)
                except Exception:
                    raise ConfigError(f"{path} is not signed by the fleet CA {ca_path}: re-issue it with "
                                      "`fleet certs init`") from None
                if not cert.not_valid_before_utc <= now <= cert.not_valid_after_utc:
                    raise ConfigError(f"{path} is not valid now (valid {cert.not_valid_before_utc:%Y-%m-%d} to "
                                      f"{cert.not_valid_after_utc:%Y-%m-%d}): re-issue it with `fleet certs init`")
                cn = [a.value for a in cert.subject.get_attributes_for_oid(NameOID.COMMON_NAME)]
                if cn != [n]:
                    raise ConfigError(f"{path} is the certificate of {cn}, not of {n!r}")
                pub = cert.public_key()
                if isinstance(pub, ed25519.Ed25519PublicKey):
                    self.verify_keys[n] = pub
                elif isinstance(pub, x25519.X25519PublicKey):
                    kx_keys[n] = pub
            if n not in self.verify_keys or n not in kx_keys:
                raise ConfigError(f"{path} must hold an Ed25519 and an X25519 certificate: re-issue it with "
                                  "`fleet certs init`")
        if missing:
            raise ConfigError(f"no signing certificate for {', '.join(missing)} in {folder}: issue them with "
                              "`fleet certs init --config <fleet config>` (it keeps the CA), or set signing: false")
        key_path = sign_paths(folder, node)[1]
        try:
            st = os.stat(key_path)
            if st.st_mode & (stat.S_IRWXG | stat.S_IRWXO):
                raise ConfigError(f"{key_path} is readable by others (mode {stat.S_IMODE(st.st_mode):o}): "
                                  f"chmod 600 {key_path}")
            own = [serialization.load_pem_private_key(b, password=None) for b in _pem_blocks(key_path.read_bytes())]
        except FileNotFoundError:
            raise ConfigError(f"missing {key_path}: issue the signing keys with `fleet certs init`") from None
        except (OSError, ValueError, TypeError) as exc:
            raise ConfigError(f"cannot read the signing key {key_path}: {exc}") from None
        self._sign = next((k for k in own if isinstance(k, ed25519.Ed25519PrivateKey)), None)
        kx = next((k for k in own if isinstance(k, x25519.X25519PrivateKey)), None)
        raw = serialization.Encoding.Raw, serialization.PublicFormat.Raw
        if (self._sign is None or kx is None
                or self._sign.public_key().public_bytes(*raw) != self.verify_keys[node].public_bytes(*raw)
                or kx.public_key().public_bytes(*raw) != kx_keys[node].public_bytes(*raw)):
            raise ConfigError(f"{key_path} does not hold the keys of {sign_paths(folder, node)[0]}: re-issue both "
                              "with `fleet certs init`")
        # The pair keys: both ends derive the same from their own X25519 key and the other's certificate.
        self._pair: dict[str, bytes] = {}
        for n in self.order:
            if n == node:
                continue
            a, b = sorted((node, n))
            info = b"fleet-pair-v1 " + " ".join((cfg.fleet, a, b)).encode()
            self._pair[n] = HKDF(hashes.SHA256(), 32, None, info).derive(kx.exchange(kx_keys[n]))
        self._me = node.encode()
        self._zero = bytes(TAG)
        self._digest_memo: tuple = (None, None, b"")

    # ------------------------------------------------------------------ sending

    def attach(self, key: str, payload: bytes, base_sig: bytes | None = None) -> bytes:
        """The attachment of a publication on `key`: a signature for the kinds that need one,
        otherwise tags for every receiver (or for the one it is addressed to)."""
        ckey = canonical(key)
        k = wire.parse_key(ckey) if "/assignment/" not in ckey else None
        if k is None or k.kind in _SIGNED_KINDS:
            return self.sign(key, payload, base_sig)
        digest = self._digest(self._me, ckey, payload)
        if ckey != key:  # addressed to one neighbour
            return self._head(b"A") + self._addressed(key.split("/")[4], digest)
        if ckey.split("/", 4)[3] in ("state", "done"):  # heard by the ground station only (not flight/)
            return self._head(b"A") + self._addressed(self.ground_station, digest)
        return self._head(b"V") + b"".join(self._zero if n == self.node else self._tag(n, digest) for n in self.order)

    def _head(self, scheme: bytes) -> bytes:
        return MAGIC + scheme + bytes([len(self._me)]) + self._me

    def _addressed(self, to: str, digest: bytes) -> bytes:
        return struct.pack("<H", self.index[to]) + self._tag(to, digest)

    def sign(self, key: str, payload: bytes, base_sig: bytes | None = None) -> bytes:
        """An S attachment: the Ed25519 signature, and a re-plan's base goal set's signature."""
        sig = self._sign.sign(_SIG_CONTEXT + canonical(key).encode() + b"\0" + payload)
        return self._head(b"S") + sig + (b"B" + base_sig if base_sig else b"")

    # ------------------------------------------------------------------ receiving

    def check(self, key: str, payload: bytes, attachment, sender: str) -> bytes | None:
        """Raise SignatureError unless `sender` (the one the key names) sent this payload on this
        key. Returns the base signature an S attachment carries (re-plans, current replies)."""
        if attachment is None:
            raise SignatureError("unsigned", "no signature")
        att = attachment if isinstance(attachment, bytes) else attachment.to_bytes()
        if len(att) < 4 or att[:2] != MAGIC:
            raise SignatureError("unsigned", "no fleet signature in the attachment")
        scheme, n = att[2:3], att[3]
        named = att[4:4 + n]
        if named != sender.encode():
            raise SignatureError("wrong_signer", f"signed by {named.decode(errors='replace')!r}, the key names "
                                                 f"{sender!r}")
        body = att[4 + n:]
        ckey = canonical(key)
        if scheme == b"S":
            pub = self.verify_keys.get(sender)
            if pub is None or len(body) not in (SIG, 2 * SIG + 1):
                raise SignatureError("bad_signature", "malformed signature")
            try:
                pub.verify(body[:SIG], _SIG_CONTEXT + ckey.encode() + b"\0" + payload)
            except Exception:
                raise SignatureError("bad_signature", f"signature of {sender} does not verify") from None
            return body[SIG + 1:] if len(body) > SIG and body[SIG:SIG + 1] == b"B" else None
        if sender not in self._pair:
            raise SignatureError("bad_signature", f"no pair key with {sender!r}")
        me = self.index[self.node]
        if scheme == b"V":
            tag = body[me * TAG:(me + 1) * TAG] if len(body) == len(self.order) * TAG else b""
        elif scheme == b"A":
            tag = b""
            for off in range(0, len(body) - 1, 2 + TAG):
                if struct.unpack_from("<H", body, off)[0] == me:
                    tag = body[off + 2:off + 2 + TAG]
        else:
            raise SignatureError("unsigned", f"unknown signature scheme {scheme!r}")
        if len(tag) != TAG or tag != self._tag(sender, self._digest(named, ckey, payload)):
            raise SignatureError("bad_signature", f"tag of {sender} does not verify")
        return None

    def check_base(self, base: wire.GoalSet, base_sig: bytes | None) -> None:
        """A re-plan's base must be a goal set the ground station signed, as it sent it."""
        if not base_sig:
            raise SignatureError("bad_base_signature", "re-plan without its goal set's signature")
        payload = wire.encode(base)
        try:
            self.verify_keys[self.ground_station].verify(
                base_sig, _SIG_CONTEXT + wire.goals_key(self.fleet).encode() + b"\0" + payload)
        except Exception:
            raise SignatureError("bad_base_signature", f"goal set {base.mission} was not signed by the ground "
                                                       "station") from None

    @staticmethod
    def signature_of(attachment) -> bytes | None:
        """The Ed25519 signature of an S attachment (what a goal set's receiver keeps for re-plans)."""
        if attachment is None:
            return None
        att = attachment if isinstance(attachment, bytes) else attachment.to_bytes()
        if att[:3] != MAGIC + b"S" or len(att) < 4:
            return None
        sig = att[4 + att[3]:4 + att[3] + SIG]
        return sig if len(sig) == SIG else None

    # ------------------------------------------------------------------ tags

    def _digest(self, sender: bytes, ckey: str, payload: bytes) -> bytes:
        memo = self._digest_memo  # an exchange put once per neighbour is hashed once
        if memo[0] is payload and memo[1] == (sender, ckey):
            return memo[2]
        h = hashlib.blake2b(_MAC_CONTEXT, digest_size=32)
        h.update(sender + b"\0" + ckey.encode() + b"\0")
        h.update(payload)
        d = h.digest()
        self._digest_memo = (payload, (sender, ckey), d)
        return d

    def _tag(self, other: str, digest: bytes) -> bytes:
        return hashlib.blake2b(digest, key=self._pair[other], digest_size=TAG).digest()


def check_assignment(reply: dict, replier: str, fleet_ids: set[str]) -> None:
    """An assignment reply is the replier's own (its key and its payload name the same robot of the
    fleet), and every entry of its table is sound: an invalid entry invalidates the whole reply."""
    if reply["robot"] != replier:
        raise wire.WireError("mismatch", f"reply of {reply['robot']!r} on {replier!r}'s key")
    if replier not in fleet_ids:
        raise wire.WireError("unknown_sender", f"robot {replier!r} is not in the fleet")
    for robot, entry in reply["table"].items():
        pos, cost, gid = entry.get("goal_pos"), entry.get("cost"), entry.get("goal_id")
        if robot not in fleet_ids:
            raise wire.WireError("unknown_sender", f"the table names {robot!r}, not in the fleet")
        if pos is not None and (not isinstance(pos, list) or len(pos) != 3 or not all(
                isinstance(v, int | float) and not isinstance(v, bool) for v in pos)
                or coordinates_error([robot], [pos]) is not None):
            raise wire.WireError("range", f"{robot}'s goal_pos is not 3 coordinates within bounds")
        if (entry["goal"] >= 0) != (pos is not None):
            raise wire.WireError("schema", f"{robot}'s entry has a goal without a position, or the reverse")
        if cost is not None and (not isinstance(cost, int | float) or isinstance(cost, bool) or math.isnan(cost)
                                 or cost < 0):
            raise wire.WireError("range", f"{robot}'s cost")
        if gid is not None and (not isinstance(gid, str) or not 0 < len(gid) <= 64):
            raise wire.WireError("schema", f"{robot}'s goal_id")


def load(cfg: FleetConfig, node: str) -> Keyring | None:
    """The keyring of `node` when the fleet signs its messages, else None (plain loopback)."""
    return Keyring(cfg, node) if enabled(cfg) else None


def key_files(folder: str | Path) -> dict[str, int]:
    """Every private key file of a certificate folder and its permission bits (for the benchmark)."""
    return {p.name: stat.S_IMODE(p.stat().st_mode) for p in sorted(Path(folder).glob("*.key"))}
