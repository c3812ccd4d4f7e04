"""MAVLink 2 signing of the autopilot link: the key file and pymavlink's signing on a connection.

The key is a 32-byte secret shared by the agent and its vehicle (one per vehicle), kept in a file of
mode 0600 (``fleet mavlink-key init``) and named by the robot's ``autopilot:`` entry (``signing_key``).
With it, everything the link sends is signed, and what the vehicle sends must be signed with the same
key: an unsigned or wrongly signed message is dropped and counted. The key itself is never logged,
shown in ``status()``, or published; only whether signing is on.

Installing it on the vehicle (see ``docs/autopilot.md``): send SETUP_SIGNING (message 256) with
the key, which ``fleet mavlink-key install`` does. PX4 then signs and checks on all its links; ArduPilot
checks on every link but USB.
"""

from __future__ import annotations

import os
import stat
import time
from pathlib import Path

from agent.autopilot.config import AutopilotError

KEY_BYTES = 32
_EPOCH_2015 = 1420070400  # MAVLink signing timestamps count 10 µs units since 2015-01-01


def write_key(path: str | Path, *, force: bool = False) -> Path:
    """A new random key in ``path`` (mode 0600; its folder is made 0700). Refuses to overwrite unless ``force``."""
    path = Path(path)
    if path.parent != Path(""):
        path.parent.mkdir(parents=True, exist_ok=True, mode=0o700)
    flags = os.O_WRONLY | os.O_CREAT | os.O_TRUNC | (0 if force else os.O_EXCL)
    try:
        fd = os.open(path, flags, 0o600)
    except FileExistsError:
        raise AutopilotError(f"{path} exists: a vehicle may already use this key (give --force to replace it)") \
            from None
    with os.fdopen(fd, "wb") as fh:
        os.fchmod(fh.fileno(), 0o600)  # O_CREAT's mode does not apply to a file that existed (--force)
        fh.write(os.urandom(KEY_BYTES))
    return path


def load_key(path: str | Path) -> bytes:
    """The key in ``path``; AutopilotError if missing, not 32 bytes, or readable by others than its owner."""
    path = Path(path)
    try:
        mode = path.stat().st_mode
        data = path.read_bytes()
    except OSError as exc:
        raise AutopilotError(f"MAVLink signing key {path}: {exc.strerror or exc}") from None
    if mode & (stat.S_IRWXG | stat.S_IRWXO):
        raise AutopilotError(f"MAVLink signing key {path} is accessible by others (mode {stat.S_IMODE(mode):o}): "
                             "chmod 600 it, the key is a secret")
    if len(data) != KEY_BYTES:
        raise AutopilotError(f"MAVLink signing key {path} must hold {KEY_BYTES} bytes, it holds {len(data)} "
                             "(make one with `fleet mavlink-key init`)")
    return data


def timestamp_now() -> int:
    """The signing timestamp for now (10 µs units since 2015), as a vehicle expects it in SETUP_SIGNING."""
    return int((max(time.time(), _EPOCH_2015) - _EPOCH_2015) * 100_000)


class Refusals:
    """Counts what a signing MAVLink parser refused: unsigned, or signed with another key (or replayed)."""

    def __init__(self):
        self.unsigned = 0
        self.bad_signature = 0
        self.by_message: dict[int, int] = {}
        self._bad_seen: dict[int, int] = {}  # id(mav) -> its badsig_count at the last refusal

    def callback(self, mav, msg_id: int) -> bool:
        """pymavlink's allow_unsigned_callback, called for each message that fails the check: never allows.

        pymavlink counts a bad signature (badsig_count) just before calling this; an unsigned message
        comes here directly."""
        bad = mav.signing.badsig_count
        if bad > self._bad_seen.get(id(mav), 0):
            self.bad_signature += 1
        else:
            self.unsigned += 1
        self._bad_seen[id(mav)] = bad
        self.by_message[msg_id] = self.by_message.get(msg_id, 0) + 1
        return False

    def total(self) -> int:
        return self.unsigned + self.bad_signature

    def describe(self) -> str:
        return f"{self.unsigned} unsigned, {self.bad_signature} with a bad signature"


def sign(mav, key: bytes, refusals: Refusals, *, link_id: int = 0) -> None:
    """Sign what ``mav`` (a pymavlink MAVLink object) sends and refuse what arrives unsigned or badly signed."""
    mav.signing.secret_key = bytes(key)
    mav.signing.sign_outgoing = True
    mav.signing.link_id = link_id
    mav.signing.timestamp = max(mav.signing.timestamp, timestamp_now())
    mav.signing.allow_unsigned_callback = refusals.callback
