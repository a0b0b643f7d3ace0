"""MAVLink I/O primitives shared by the companion's link and the simulator's link."""
from __future__ import annotations

import struct
import time


class LinkError(RuntimeError):
    """A link could not be opened (bad connection string, port in use, no such device)."""


class WriteSink:
    """The ``file`` of a pymavlink ``MAVLink`` object: encoded bytes go to ``link._write``."""

    def __init__(self, link):
        self.link = link

    def write(self, buf: bytes) -> None:
        self.link._write(buf)


class Tlog:
    """A ``.tlog``: every packet prefixed by a big-endian uint64 of microseconds since the epoch
    (what pymavlink's ``mavlogfile`` and MAVProxy read). Flushed on every ``flush()``."""

    def __init__(self, path):
        self.f = open(path, "wb")

    def write(self, buf: bytes) -> None:
        self.f.write(struct.pack(">Q", int(time.time() * 1e6)) + bytes(buf))

    def flush(self) -> None:
        self.f.flush()

    def close(self) -> None:
        if not self.f.closed:
            self.f.close()
