"""Who may command: MAVLink 2 signing keys, signing on a pymavlink link, sender allowlists.

Shared by the companion and the bundled simulator (``sim_bridge``). Nothing here logs or prints a
key: :class:`SigningKey` is ``bytes`` with a redacted ``repr``/``str``; only its fingerprint (the
first 8 hex digits of SHA-256 of the key) may appear in logs.

Keys
    A key is 32 bytes. Files hold either exactly 32 raw bytes or 64 hex digits (whitespace and a
    ``0x`` prefix allowed); environment variables hold 64 hex digits (or 32 raw bytes). An all-zero
    key is refused (MAVLink reads it as "signing off"). A key file that group or others can
    access (``mode & 0o077``) is refused with :class:`SigningKeyError`, as ssh does with private
    keys (``chmod 600 FILE``); ``allow_insecure=True`` turns that into a warning.
    ``python -m companion.base.security gen FILE`` writes a new random key file with mode 0600.

Signing (:func:`setup_signing`, or :class:`LinkPolicy` which also holds an allowlist)
    Outgoing frames are signed; incoming frames must carry a good signature except HEARTBEAT,
    RADIO_STATUS, ADSB_VEHICLE and COLLISION, which PX4 accepts unsigned. How pymavlink 2.4.50
    reports a rejected frame: ``MAVLink.decode`` raises ``MAVError("Invalid signature")``; with
    ``robust_parsing`` (the default of ``mavutil`` connections and of sim_bridge links)
    ``parse_char`` turns that into a ``BAD_DATA`` message whose ``reason`` is
    ``"Invalid signature"``; without it the exception reaches the caller of ``parse_buffer`` /
    ``recv_msg``. The allow-unsigned callback is called for unsigned frames *and* for frames whose
    signature failed, with ``(mav, msgid)`` only, so the counters here tell the two apart by
    wrapping the signature check (see below).

    pymavlink 2.4.50's ``check_signature`` stores a stream's timestamp *before* it verifies the
    signature, so one forged frame carrying a victim's (link id, sysid, compid) and a timestamp of
    2**48 - 1 makes every later genuine frame of that stream "old" -- a denial of service by anyone
    on the link -- and forged frames with random ids grow ``stream_timestamps`` without bound.
    :func:`setup_signing` therefore installs a checked replacement on the ``MAVLink`` object
    (as the C library does: signature first, then the timestamp rules of the MAVLink 2 signing
    spec, then the update; at most ``MAX_STREAMS`` streams remembered).

Allowlists (:class:`Allowlist`)
    ``"SYS:COMP"`` entries (``*`` = any), e.g. ``["255:190", "1:*"]``; an empty list allows all.
"""
from __future__ import annotations

import functools
import hashlib
import hmac
import logging
import os
import secrets
import stat
import struct
import sys
import time
from collections import Counter
from pathlib import Path
from typing import Iterable

log = logging.getLogger(__name__)

KEY_LEN = 32
DEFAULT_KEY_ENV = "MAVLINK_SIGNING_KEY"
MAX_KEY_FILE_BYTES = 4096
MAX_STREAMS = 1024  # (link id, sysid, compid) timestamps remembered
EPOCH_2015 = 1420070400  # MAVLink signing timestamps: 10 us units since 2015-01-01 00:00 UTC
NEW_STREAM_WINDOW = 6000 * 1000  # a new stream may be up to one minute behind our timestamp

# What PX4 accepts unsigned (mavlink_receiver / accept_unsigned_callback)
MSG_HEARTBEAT, MSG_RADIO_STATUS, MSG_ADSB_VEHICLE, MSG_COLLISION = 0, 109, 246, 247
UNSIGNED_OK = frozenset({MSG_HEARTBEAT, MSG_RADIO_STATUS, MSG_ADSB_VEHICLE, MSG_COLLISION})
SIGNATURE_REASON = "Invalid signature"


class SigningKeyError(ValueError):
    """A signing key could not be loaded: missing, wrong length or format, unsafe file mode."""


class SigningKey(bytes):
    """32 key bytes that never show themselves in a repr, str, f-string or log line."""

    def __new__(cls, raw: bytes):
        raw = bytes(raw)
        if len(raw) != KEY_LEN:
            raise SigningKeyError(f"a MAVLink 2 signing key is {KEY_LEN} bytes, got {len(raw)}")
        if not any(raw):
            raise SigningKeyError("an all-zero signing key means 'signing off' in MAVLink; refused")
        return super().__new__(cls, raw)

    @property
    def fingerprint(self) -> str:
        """First 8 hex digits of SHA-256(key): safe to log, enough to tell keys apart."""
        return hashlib.sha256(bytes(self)).hexdigest()[:8]

    def __repr__(self) -> str:
        return f"SigningKey(fingerprint={self.fingerprint})"

    __str__ = __repr__

    def __format__(self, spec) -> str:
        return repr(self)


def parse_key(data: bytes | str, source: str = "key") -> SigningKey:
    """A key from 64 hex digits (whitespace and ``0x`` allowed) or exactly 32 raw bytes."""
    if isinstance(data, str):
        try:
            raw = data.encode("utf-8", "surrogateescape")
        except UnicodeError:
            raise SigningKeyError(f"{source}: not text nor bytes") from None
    else:
        raw = bytes(data)
    text = raw.strip()
    if text[:2].lower() == b"0x":
        text = text[2:]
    text = b"".join(text.split())
    if len(text) == 2 * KEY_LEN and all(c in b"0123456789abcdefABCDEF" for c in text):
        return SigningKey(bytes.fromhex(text.decode("ascii")))
    if len(raw) == KEY_LEN:
        return SigningKey(raw)
    hexish = all(c in b"0123456789abcdefABCDEF" for c in text)
    if hexish and text:
        raise SigningKeyError(f"{source}: {len(text)} hex digits; a signing key is {2 * KEY_LEN} hex digits "
                              f"({KEY_LEN} bytes)")
    raise SigningKeyError(f"{source}: expected {2 * KEY_LEN} hex digits or {KEY_LEN} raw bytes, "
                          f"got {len(raw)} bytes that are neither")


def check_key_file_mode(path: str | Path, allow_insecure: bool = False) -> None:
    """Refuse (or with ``allow_insecure`` warn about) a key file that group/others can access."""
    if os.name != "posix":
        return
    st = os.stat(path)
    if not stat.S_ISREG(st.st_mode):
        raise SigningKeyError(f"{path}: not a regular file")
    if st.st_mode & 0o077:
        msg = (f"{path}: key file is accessible by group/others (mode {stat.S_IMODE(st.st_mode):04o}); "
               f"run: chmod 600 {path}")
        if not allow_insecure:
            raise SigningKeyError(msg)
        log.warning("%s (accepted: allow_insecure)", msg)
    if hasattr(os, "getuid") and st.st_uid != os.getuid():
        log.warning("%s: key file is owned by uid %d, not by this user", path, st.st_uid)


def load_key_file(path: str | Path, allow_insecure: bool = False) -> SigningKey:
    path = Path(path)
    try:
        check_key_file_mode(path, allow_insecure)
        with open(path, "rb") as fh:
            data = fh.read(MAX_KEY_FILE_BYTES + 1)
    except FileNotFoundError:
        raise SigningKeyError(f"{path}: no such key file") from None
    except OSError as err:
        raise SigningKeyError(f"{path}: cannot read key file: {err.strerror}") from None
    if len(data) > MAX_KEY_FILE_BYTES:
        raise SigningKeyError(f"{path}: larger than {MAX_KEY_FILE_BYTES} bytes, not a key file")
    key = parse_key(data, str(path))
    log.info("signing key loaded from %s (fingerprint %s)", path, key.fingerprint)
    return key


def load_key_env(name: str = DEFAULT_KEY_ENV) -> SigningKey:
    env = getattr(os, "environb", None)
    raw = env.get(name.encode()) if env is not None else (os.environ.get(name) or "").encode() or None
    if raw is None or raw == b"":
        raise SigningKeyError(f"environment variable {name} is not set or empty")
    key = parse_key(raw, f"environment variable {name}")
    log.info("signing key loaded from environment variable %s (fingerprint %s)", name, key.fingerprint)
    return key


def load_key(file: str | Path | None = None, env: str | None = None,
             allow_insecure: bool = False) -> SigningKey | None:
    """The key from ``file`` or from the environment variable ``env`` (not both); None if neither."""
    if file and env:
        raise SigningKeyError("give the signing key as a file or an environment variable, not both")
    if file:
        return load_key_file(file, allow_insecure)
    if env:
        return load_key_env(env)
    return None


def generate_key_file(path: str | Path) -> SigningKey:
    """Write a fresh random key (64 hex digits) to a new file with mode 0600."""
    key = SigningKey(secrets.token_bytes(KEY_LEN))
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    with os.fdopen(fd, "w") as fh:
        fh.write(bytes(key).hex() + "\n")
    return key


def signing_timestamp(now: float | None = None) -> int:
    """MAVLink 2 signing timestamp (10 us units since 2015-01-01) for wall time ``now``."""
    now = time.time() if now is None else now
    return int(max(0.0, now - EPOCH_2015) * 100_000)


# --------------------------------------------------------------------------- signing
class SigningGuard:
    """The allow-unsigned callback and the counters of one signed link.

    ``counters``: ``rejected_unsigned``, ``rejected_bad_signature`` (bad HMAC, replayed or too old
    timestamp), ``allowed_unsigned`` (HEARTBEAT & co. without a signature), ``allowed_bad_signature``
    (HEARTBEAT & co. with a failed signature: accepted as unsigned, as pymavlink and PX4 do),
    ``replayed`` (a subset of rejected_bad_signature: good HMAC, timestamp not newer).
    ``rejected_by_msgid``: rejections per message id (at most 256 ids, the rest under -1).
    """

    def __init__(self, allowed_unsigned: Iterable[int] = UNSIGNED_OK):
        self.allowed = frozenset(int(i) for i in allowed_unsigned)
        self.counters: Counter = Counter()
        self.rejected_by_msgid: Counter = Counter()
        self._bad_sig = False  # set by the signature check just before the callback runs

    def allow_unsigned(self, mav, msgid: int) -> bool:
        bad_sig, self._bad_sig = self._bad_sig, False
        kind = "bad_signature" if bad_sig else "unsigned"
        if msgid in self.allowed:
            self.counters[f"allowed_{kind}"] += 1
            return True
        self.counters[f"rejected_{kind}"] += 1
        key = msgid if (msgid in self.rejected_by_msgid or len(self.rejected_by_msgid) < 256) else -1
        self.rejected_by_msgid[key] += 1
        return False

    @property
    def rejected(self) -> int:
        return self.counters["rejected_unsigned"] + self.counters["rejected_bad_signature"]

    def stats(self) -> dict:
        return {k: int(self.counters[k]) for k in ("rejected_unsigned", "rejected_bad_signature",
                                                   "allowed_unsigned", "allowed_bad_signature", "replayed")}


def _check_signature(mav, guard: SigningGuard, msgbuf, srcSystem: int, srcComponent: int) -> bool:
    """MAVLink 2 signature check in the C library's order: HMAC, then timestamp, then update."""
    guard._bad_sig = True
    sg = mav.signing
    h = hashlib.sha256()
    h.update(sg.secret_key)
    h.update(msgbuf[:-6])
    if not hmac.compare_digest(h.digest()[:6], bytes(msgbuf[-6:])):
        return False
    link_id = msgbuf[-13]
    tlow, thigh = struct.unpack("<IH", bytes(msgbuf[-12:-6]))
    ts = tlow + (thigh << 32)
    key = (link_id, srcSystem, srcComponent)
    last = sg.stream_timestamps.get(key)
    if last is not None:
        if ts <= last:
            guard.counters["replayed"] += 1
            return False
    elif ts + NEW_STREAM_WINDOW < sg.timestamp:
        guard.counters["replayed"] += 1
        return False
    if last is None and len(sg.stream_timestamps) >= MAX_STREAMS:
        sg.stream_timestamps.pop(next(iter(sg.stream_timestamps)))
    sg.stream_timestamps[key] = ts
    sg.timestamp = max(sg.timestamp, ts)
    guard._bad_sig = False
    return True


def setup_signing(conn, key: bytes, sign_outgoing: bool = True, allowed_unsigned: Iterable[int] = UNSIGNED_OK,
                  link_id: int = 0, initial_timestamp: int | None = None,
                  guard: SigningGuard | None = None) -> SigningGuard:
    """Turn MAVLink 2 signing on for ``conn`` (a ``mavutil`` connection or a ``MAVLink`` object).

    Equivalent to ``conn.setup_signing(key, sign_outgoing, allow_unsigned_callback=...)`` plus the
    fixed signature check and counters; returns the :class:`SigningGuard` holding the counters.
    """
    if not isinstance(key, SigningKey):
        key = SigningKey(key)
    mav = getattr(conn, "mav", conn)
    guard = guard or SigningGuard(allowed_unsigned)
    sg = mav.signing
    sg.secret_key = bytes(key)
    sg.sign_outgoing = bool(sign_outgoing)
    sg.allow_unsigned_callback = guard.allow_unsigned
    sg.link_id = int(link_id) & 0xFF
    sg.timestamp = signing_timestamp() if initial_timestamp is None else int(initial_timestamp)
    sg.stream_timestamps = {}
    mav.check_signature = functools.partial(_check_signature, mav, guard)
    log.info("MAVLink 2 signing on (key fingerprint %s, link id %d, unsigned allowed: %s)",
             key.fingerprint, sg.link_id, sorted(guard.allowed))
    return guard


def disable_signing(conn) -> None:
    mav = getattr(conn, "mav", conn)
    sg = mav.signing
    sg.secret_key, sg.sign_outgoing, sg.allow_unsigned_callback = None, False, None
    mav.__dict__.pop("check_signature", None)


def is_signature_rejection(msg) -> bool:
    """True for the BAD_DATA that pymavlink (robust parsing) makes of a rejected frame."""
    return msg.get_type() == "BAD_DATA" and SIGNATURE_REASON in str(getattr(msg, "reason", ""))


def frame_sender(buf) -> tuple[int, int, int, bool] | None:
    """(sysid, compid, msgid, signed) from the header of a raw MAVLink frame, or None."""
    b = bytes(buf)
    if len(b) >= 10 and b[0] == 0xFD:
        return b[5], b[6], b[7] | (b[8] << 8) | (b[9] << 16), bool(b[2] & 1)
    if len(b) >= 6 and b[0] == 0xFE:
        return b[3], b[4], b[5], False
    return None


# --------------------------------------------------------------------------- allowlists
class Allowlist:
    """Which (sysid, compid) senders are listened to. Empty = everyone.

    Entries ``"SYS:COMP"``, ``"SYS"`` (= ``SYS:*``), ``"*:COMP"``; numbers 0..255. ``counters``
    holds ``rejected`` and ``rejected_by_sender`` (at most 256 senders listed).
    """

    def __init__(self, entries: Iterable[tuple[int | None, int | None]] = ()):
        self.entries = tuple(entries)
        self.counters: Counter = Counter()
        self.rejected_by_sender: Counter = Counter()

    @classmethod
    def parse(cls, spec: str | Iterable[str] | None) -> "Allowlist":
        if spec is None:
            return cls()
        items = spec.split(",") if isinstance(spec, str) else [p for s in spec for p in str(s).split(",")]
        out = []
        for it in items:
            it = it.strip()
            if not it:
                continue
            s, sep, c = it.partition(":")
            out.append((cls._num(s, it), cls._num(c, it) if sep else None))
        return cls(out)

    @staticmethod
    def _num(s: str, item: str) -> int | None:
        s = s.strip()
        if s == "*":
            return None
        try:
            v = int(s, 0)
        except ValueError:
            raise ValueError(f"allowlist entry {item!r}: expected SYS:COMP with numbers 0..255 or *") from None
        if not 0 <= v <= 255:
            raise ValueError(f"allowlist entry {item!r}: {v} not in 0..255")
        return v

    @property
    def enabled(self) -> bool:
        return bool(self.entries)

    def allows(self, sysid: int, compid: int) -> bool:
        if not self.entries:
            return True
        return any((s is None or s == sysid) and (c is None or c == compid) for s, c in self.entries)

    def check(self, msg) -> bool:
        """True if ``msg``'s sender is allowed; counts the rejection otherwise."""
        sender = (msg.get_srcSystem(), msg.get_srcComponent())
        if self.allows(*sender):
            return True
        self.counters["rejected"] += 1
        key = sender if (sender in self.rejected_by_sender or len(self.rejected_by_sender) < 256) else (-1, -1)
        self.rejected_by_sender[key] += 1
        return False

    def __str__(self) -> str:
        if not self.entries:
            return "*"
        f = lambda v: "*" if v is None else str(v)  # noqa: E731
        return ",".join(f"{f(s)}:{f(c)}" for s, c in self.entries)


class RateLimitedLog:
    """Log the first ``burst`` events of a kind, then at most one line per ``period_s``."""

    def __init__(self, logger: logging.Logger, period_s: float = 5.0, burst: int = 5):
        self.logger, self.period, self.burst = logger, period_s, burst
        self.seen: Counter = Counter()
        self.last: dict = {}

    def __call__(self, level: int, kind: str, fmt: str, *args) -> None:
        self.seen[kind] += 1
        n = self.seen[kind]
        now = time.monotonic()
        if n <= self.burst or now - self.last.get(kind, -1e9) >= self.period:
            self.last[kind] = now
            suffix = f" ({n} so far)" if n > 1 else ""
            self.logger.log(level, fmt + suffix, *args)


class LinkPolicy:
    """Signing + allowlist for one link, with counters and rate-limited logging.

    >>> policy = LinkPolicy(load_key(file="mav.key"), Allowlist.parse("1:1"))
    >>> policy.attach(conn)                 # a mavutil connection or a MAVLink object
    >>> msgs = [m for m in msgs if policy.accept(m)]
    >>> policy.stats()
    """

    def __init__(self, key: bytes | None = None, allowlist: Allowlist | None = None,
                 allowed_unsigned: Iterable[int] = UNSIGNED_OK, name: str = "link",
                 logger: logging.Logger | None = None):
        self.key = SigningKey(key) if key is not None and not isinstance(key, SigningKey) else key
        self.allowlist = allowlist or Allowlist()
        self.guard = SigningGuard(allowed_unsigned)
        self.name = name
        self.rlog = RateLimitedLog(logger or log)

    @property
    def signing(self) -> bool:
        return self.key is not None

    def attach(self, conn, link_id: int = 0) -> "LinkPolicy":
        if self.key is not None:
            setup_signing(conn, self.key, True, self.guard.allowed, link_id, guard=self.guard)
        return self

    def accept(self, msg) -> bool:
        """False for signature rejections (logged) and for senders not on the allowlist (logged);
        other BAD_DATA also gives False but is left to the caller to count."""
        if msg.get_type() == "BAD_DATA":
            if is_signature_rejection(msg):
                who = frame_sender(getattr(msg, "data", b""))
                if who:
                    s, c, mid, signed = who
                    self.rlog(logging.WARNING, "sig", "%s: rejected %s message id %d from %d/%d",
                              self.name, "badly signed" if signed else "unsigned", mid, s, c)
                else:
                    self.rlog(logging.WARNING, "sig", "%s: rejected a frame without a valid signature",
                              self.name)
            return False
        if not self.allowlist.check(msg):
            self.rlog(logging.WARNING, "allow", "%s: ignored %s from %d/%d (not on allowlist %s)",
                      self.name, msg.get_type(), msg.get_srcSystem(), msg.get_srcComponent(),
                      self.allowlist)
            return False
        return True

    def stats(self) -> dict:
        out = {f"signing_{k}": v for k, v in self.guard.stats().items()} if self.signing else {}
        if self.allowlist.enabled:
            out["allowlist_rejected"] = int(self.allowlist.counters["rejected"])
        return out


def main(argv=None) -> int:
    import argparse

    p = argparse.ArgumentParser(prog="python -m companion.base.security",
                                description="MAVLink 2 signing keys: generate a key file, show a fingerprint")
    sub = p.add_subparsers(dest="cmd", required=True)
    g = sub.add_parser("gen", help="write a new random key (64 hex digits, mode 0600) to a new file")
    g.add_argument("file")
    f = sub.add_parser("fingerprint", help="print the fingerprint of a key file or environment variable")
    f.add_argument("file", nargs="?")
    f.add_argument("--env", help="environment variable holding the key")
    a = p.parse_args(argv)
    try:
        if a.cmd == "gen":
            key = generate_key_file(a.file)
        else:
            key = load_key(a.file, a.env or (None if a.file else DEFAULT_KEY_ENV))
    except (SigningKeyError, OSError) as err:
        print(f"companion.base.security: {err}", file=sys.stderr)
        return 2
    print(key.fingerprint)
    return 0


if __name__ == "__main__":
    sys.exit(main())
