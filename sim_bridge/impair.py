"""A UDP link impairment proxy for loopback tests: loss, delay + jitter, duplication, reordering,
outage bursts. Seeded, bounded, with statistics.

    A (e.g. the simulator)  --udp-->  [listen port | proxy | own port]  --udp-->  B = target
                            <--udp--                                   <--udp--

Side A sends to the proxy's ``listen`` port; the proxy remembers A's address (the last datagram's
source) and forwards to ``target`` from its own socket; what B sends back to that socket goes to
A. So the simulator with ``--link udpout:127.0.0.1:LISTEN`` and a companion listening on
``udpin:0.0.0.0:TARGET`` talk through the proxy unchanged.

Each direction (``a2b``, ``b2a``) has its own :class:`Impairment` and its own random generator,
seeded from ``seed`` (the drop/duplicate/delay decisions for the n-th datagram of a direction are
the same run to run). Outage bursts: scheduled ``outages`` (start, duration) in seconds after
start, Poisson ones (``outage_rate_hz`` starts per second, each ``outage_s`` long; the schedule
comes from ``seed`` alone, so equal settings give the same outages in both directions), or
:meth:`ImpairProxy.outage` now. Everything is bounded: delays <= 10 s, at most ``max_queue``
datagrams held (overflow dropped and counted), at most 256 datagrams read per wake-up.

In-process (tests, benchmarks)::

    with ImpairProxy(listen_port, ("127.0.0.1", companion_port),
                     a2b=Impairment(loss=0.1, jitter_ms=20), seed=1) as px:
        ...
        px.outage(2.0)            # nothing passes for 2 s
        px.stats()

Command line: ``python -m sim_bridge.impair --help``.
"""
from __future__ import annotations

import argparse
import heapq
import itertools
import json
import math
import random
import select
import signal
import socket
import sys
import threading
import time
from collections import Counter, deque
from dataclasses import dataclass

MAX_DELAY_MS = 10_000.0
MAX_DATAGRAM = 65535


@dataclass(frozen=True)
class Impairment:
    """What happens to the datagrams of one direction."""

    loss: float = 0.0            # probability a datagram is dropped
    delay_ms: float = 0.0        # base one-way delay
    jitter_ms: float = 0.0       # + uniform in [-jitter, +jitter], the total clipped to >= 0
    duplicate: float = 0.0       # probability a datagram is sent twice (the copy has its own delay)
    reorder: float = 0.0         # probability a datagram is held back an extra reorder_ms
    reorder_ms: float = 20.0
    outage_rate_hz: float = 0.0  # Poisson rate of outage starts
    outage_s: float = 0.0        # length of each Poisson outage
    outages: tuple[tuple[float, float], ...] = ()  # scheduled (start_s, duration_s) after start

    def __post_init__(self):
        for name in ("loss", "duplicate", "reorder"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and 0.0 <= v <= 1.0):
                raise ValueError(f"{name} must be a probability in [0, 1], got {v!r}")
        for name in ("delay_ms", "jitter_ms", "reorder_ms"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and 0.0 <= v <= MAX_DELAY_MS):
                raise ValueError(f"{name} must be in [0, {MAX_DELAY_MS:g}] ms, got {v!r}")
        if not (0.0 <= self.outage_rate_hz <= 100.0 and 0.0 <= self.outage_s <= 3600.0):
            raise ValueError("outage_rate_hz must be in [0, 100] and outage_s in [0, 3600]")
        for o in self.outages:
            if len(o) != 2 or not all(math.isfinite(x) and x >= 0 for x in o):
                raise ValueError(f"outages: (start_s, duration_s) pairs >= 0, got {o!r}")
        object.__setattr__(self, "outages", tuple((float(a), float(b)) for a, b in self.outages))

    @property
    def max_delay_ms(self) -> float:
        return self.delay_ms + self.jitter_ms + (self.reorder_ms if self.reorder > 0 else 0.0)

    @property
    def clean(self) -> bool:
        return self == Impairment()


class _Direction:
    def __init__(self, name: str, imp: Impairment, seed: int, t0: float):
        self.name = name
        self.rng = random.Random(f"{seed}:{name}")
        self.t0 = t0
        self.seed = seed
        self.manual_until = -math.inf
        self.counters: Counter = Counter()
        self.delays = deque(maxlen=20_000)  # applied delays [ms], for statistics
        self.d_min, self.d_max, self.d_sum, self.d_n = math.inf, 0.0, 0.0, 0
        self.seq_in = 0
        self.max_seq_out = -1
        self.set(imp)

    def set(self, imp: Impairment) -> None:
        self.imp = imp
        self.out_rng = random.Random(f"{self.seed}:outages")
        self.next_outage = self._draw_outage(0.0)

    def _draw_outage(self, after_s: float):
        imp = self.imp
        if imp.outage_rate_hz <= 0 or imp.outage_s <= 0:
            return None
        start = after_s + self.out_rng.expovariate(imp.outage_rate_hz)
        return (start, start + imp.outage_s)

    def in_outage(self, now: float) -> bool:
        if now < self.manual_until:
            return True
        t = now - self.t0
        for a, d in self.imp.outages:
            if a <= t < a + d:
                return True
        while self.next_outage is not None and t >= self.next_outage[1]:
            self.counters["outages"] += 1
            self.next_outage = self._draw_outage(self.next_outage[1])
        return self.next_outage is not None and self.next_outage[0] <= t

    def decide(self, now: float) -> list[tuple[float, int]]:
        """(delay [s], sequence number) of each copy to send of the next datagram ([] = dropped)."""
        self.counters["rx"] += 1
        seq = self.seq_in
        self.seq_in += 1
        imp, rng = self.imp, self.rng
        # draw the same numbers for every datagram whatever the outcome: decisions of datagram n
        # do not depend on what happened to the earlier ones
        u_loss, u_dup, u_re, j1, j2 = (rng.random() for _ in range(5))
        if self.in_outage(now):
            self.counters["dropped_outage"] += 1
            return []
        if u_loss < imp.loss:
            self.counters["dropped_loss"] += 1
            return []
        out = [self._delay(j1, u_re < imp.reorder)]
        if u_dup < imp.duplicate:
            self.counters["duplicated"] += 1
            out.append(self._delay(j2, False))
        return [(d, seq) for d in out]

    def _delay(self, u: float, held: bool) -> float:
        imp = self.imp
        d = max(0.0, imp.delay_ms + (2.0 * u - 1.0) * imp.jitter_ms)
        if held:
            self.counters["held_back"] += 1
            d += imp.reorder_ms
        self.delays.append(d)
        self.d_min, self.d_max, self.d_sum = min(self.d_min, d), max(self.d_max, d), self.d_sum + d
        self.d_n += 1
        return d / 1000.0

    def sent(self, seq: int) -> None:
        self.counters["tx"] += 1
        if seq < self.max_seq_out:
            self.counters["reordered"] += 1  # left after a later datagram
        self.max_seq_out = max(self.max_seq_out, seq)

    def stats(self) -> dict:
        c = self.counters
        n = c["rx"]
        nd = self.d_n
        return {
            "rx": n, "tx": c["tx"], "dropped_loss": c["dropped_loss"], "dropped_outage": c["dropped_outage"],
            "dropped_overflow": c["dropped_overflow"], "dropped_no_peer": c["dropped_no_peer"],
            "duplicated": c["duplicated"], "held_back": c["held_back"], "reordered": c["reordered"],
            "send_errors": c["send_errors"], "outages_completed": c["outages"],
            "loss_rate": (c["dropped_loss"] / n) if n else 0.0,
            "delay_ms": {"min": self.d_min if nd else None, "max": self.d_max if nd else None,
                         "mean": (self.d_sum / nd) if nd else None},
            "impairment": {k: v for k, v in self.imp.__dict__.items()},
        }


class ImpairProxy:
    """See the module docstring. ``start()``/``stop()`` or a ``with`` block; serves in a thread."""

    def __init__(self, listen_port: int, target: tuple[str, int], a2b: Impairment | None = None,
                 b2a: Impairment | None = None, seed: int = 0, listen_host: str = "127.0.0.1",
                 bind_port: int = 0, max_queue: int = 10_000):
        self.target = (target[0], int(target[1]))
        self.sock_a = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock_a.bind((listen_host, int(listen_port)))
        self.sock_b = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock_b.bind((listen_host, int(bind_port)))
        for s in (self.sock_a, self.sock_b):
            s.setblocking(False)
            try:
                s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 21)
            except OSError:
                pass
        self.listen = self.sock_a.getsockname()
        self.b_port = self.sock_b.getsockname()[1]
        self.peer_a: tuple[str, int] | None = None
        self.t0 = time.monotonic()
        self.dirs = {"a2b": _Direction("a2b", a2b or Impairment(), seed, self.t0),
                     "b2a": _Direction("b2a", b2a or Impairment(), seed, self.t0)}
        self.max_queue = int(max_queue)
        self.heap: list = []
        self._tie = itertools.count()
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self.thread: threading.Thread | None = None

    # ------------------------------------------------------------------ control
    def start(self) -> "ImpairProxy":
        self.t0 = time.monotonic()
        for d in self.dirs.values():
            d.t0 = self.t0
        self.thread = threading.Thread(target=self.run, name="impair-proxy", daemon=True)
        self.thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        if self.thread is not None:
            self.thread.join(timeout=5)
        for s in (self.sock_a, self.sock_b):
            s.close()

    def __enter__(self) -> "ImpairProxy":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()

    def set(self, a2b: Impairment | None = None, b2a: Impairment | None = None) -> None:
        """Change the impairments on the fly (a benchmark sweeping loss rates)."""
        with self._lock:
            if a2b is not None:
                self.dirs["a2b"].set(a2b)
            if b2a is not None:
                self.dirs["b2a"].set(b2a)

    def outage(self, duration_s: float, direction: str = "both") -> None:
        """Drop everything (of one direction or both) from now for ``duration_s``."""
        until = time.monotonic() + max(0.0, min(float(duration_s), 3600.0))
        for name, d in self.dirs.items():
            if direction in ("both", name):
                d.manual_until = until

    def stats(self) -> dict:
        with self._lock:
            return {"listen": list(self.listen), "target": list(self.target), "proxy_port_b": self.b_port,
                    "peer_a": list(self.peer_a) if self.peer_a else None, "queued": len(self.heap),
                    "uptime_s": round(time.monotonic() - self.t0, 3),
                    **{k: d.stats() for k, d in self.dirs.items()}}

    # ------------------------------------------------------------------ loop
    def _enqueue(self, dname: str, data: bytes, now: float) -> None:
        d = self.dirs[dname]
        for delay, seq in d.decide(now):
            if len(self.heap) >= self.max_queue:
                d.counters["dropped_overflow"] += 1
                continue
            heapq.heappush(self.heap, (now + delay, next(self._tie), dname, seq, data))

    def _flush(self, now: float) -> None:
        while self.heap and self.heap[0][0] <= now:
            _, _, dname, seq, data = heapq.heappop(self.heap)
            d = self.dirs[dname]
            if dname == "a2b":
                sock, addr = self.sock_b, self.target
            else:
                sock, addr = self.sock_a, self.peer_a
            if addr is None:
                d.counters["dropped_no_peer"] += 1
                continue
            try:
                sock.sendto(data, addr)
            except OSError:  # peer not listening (ECONNREFUSED), buffer full
                d.counters["send_errors"] += 1
                continue
            d.sent(seq)

    def _read(self, sock, dname: str) -> None:
        for _ in range(256):
            try:
                data, addr = sock.recvfrom(MAX_DATAGRAM)
            except (BlockingIOError, InterruptedError):
                return
            except OSError:  # ECONNREFUSED of an earlier send, reported on recv
                continue
            now = time.monotonic()
            with self._lock:
                if dname == "a2b":
                    self.peer_a = addr
                self._enqueue(dname, data, now)

    def run(self) -> None:
        socks = {self.sock_a: "a2b", self.sock_b: "b2a"}
        while not self._stop.is_set():
            now = time.monotonic()
            timeout = 0.05
            if self.heap:
                timeout = min(timeout, max(0.0, self.heap[0][0] - now))
            try:
                ready, _, _ = select.select(list(socks), [], [], timeout)
            except (OSError, ValueError):
                break
            for s in ready:
                self._read(s, socks[s])
            with self._lock:
                self._flush(time.monotonic())


# ---------------------------------------------------------------------- command line
def _addr(s: str) -> tuple[str, int]:
    host, _, port = s.rpartition(":")
    try:
        return (host or "127.0.0.1", int(port))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected HOST:PORT or PORT, got {s!r}") from None


def _outage(s: str) -> tuple[float, float]:
    a, sep, b = s.partition("+")
    try:
        return float(a), float(b)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected START+DURATION seconds, got {s!r}") from None


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m sim_bridge.impair", formatter_class=argparse.RawDescriptionHelpFormatter,
        description="UDP link impairment proxy between two loopback endpoints.",
        epilog="""example: simulator -> proxy :14541 -> companion :14540, 10 % loss, 20 ms jitter
  python -m sim_bridge.impair --listen 14541 --target 127.0.0.1:14540 --loss 0.1 --delay-ms 5 --jitter-ms 20
  sim-bridge --link udpout:127.0.0.1:14541 --bind 0        # the simulator sends to the proxy
  companion run ... udpin:0.0.0.0:14540                      # the companion listens as usual
Options apply to both directions unless --direction a2b|b2a (a2b: listen side -> target).
On SIGINT/SIGTERM or after --duration the statistics are printed (JSON with --json).""")
    p.add_argument("--listen", type=_addr, required=True, metavar="[HOST:]PORT",
                   help="where side A sends (default host 127.0.0.1)")
    p.add_argument("--target", type=_addr, required=True, metavar="HOST:PORT", help="side B")
    p.add_argument("--bind", type=int, default=0, help="local port toward the target (default any)")
    p.add_argument("--direction", choices=["both", "a2b", "b2a"], default="both")
    p.add_argument("--loss", type=float, default=0.0, help="drop probability")
    p.add_argument("--delay-ms", type=float, default=0.0)
    p.add_argument("--jitter-ms", type=float, default=0.0, help="uniform +- jitter on the delay")
    p.add_argument("--duplicate", type=float, default=0.0, help="duplication probability")
    p.add_argument("--reorder", type=float, default=0.0, help="probability a datagram is held back")
    p.add_argument("--reorder-ms", type=float, default=20.0, help="how long a held-back datagram waits extra")
    p.add_argument("--outage-every", type=float, default=0.0, metavar="S",
                   help="mean seconds between random outages (Poisson; 0 = none)")
    p.add_argument("--outage-s", type=float, default=0.0, help="length of each random outage")
    p.add_argument("--outage", type=_outage, action="append", default=[], metavar="START+DUR",
                   help="a scheduled outage, seconds after start (repeatable)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--max-queue", type=int, default=10_000)
    p.add_argument("--duration", type=float, help="stop after this many seconds")
    p.add_argument("--json", action="store_true", help="statistics as JSON")
    return p


def main(argv=None) -> int:
    a = build_parser().parse_args(argv)
    try:
        imp = Impairment(loss=a.loss, delay_ms=a.delay_ms, jitter_ms=a.jitter_ms, duplicate=a.duplicate,
                         reorder=a.reorder, reorder_ms=a.reorder_ms,
                         outage_rate_hz=1.0 / a.outage_every if a.outage_every > 0 else 0.0,
                         outage_s=a.outage_s, outages=tuple(a.outage))
        clean = Impairment()
        px = ImpairProxy(a.listen[1], a.target, a2b=imp if a.direction in ("both", "a2b") else clean,
                         b2a=imp if a.direction in ("both", "b2a") else clean, seed=a.seed,
                         listen_host=a.listen[0], bind_port=a.bind, max_queue=a.max_queue)
    except (ValueError, OSError) as err:
        print(f"impair: {err}", file=sys.stderr)
        return 2
    done = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: done.set())
    px.start()
    print(f"impair: {a.listen[0]}:{px.listen[1]} <-> {a.target[0]}:{a.target[1]} (proxy port {px.b_port})",
          file=sys.stderr, flush=True)
    try:
        done.wait(a.duration)
    except KeyboardInterrupt:
        pass
    st = px.stats()
    px.stop()
    if a.json:
        print(json.dumps(st, indent=1))
    else:
        for k in ("a2b", "b2a"):
            d = st[k]
            print(f"{k}: rx {d['rx']} tx {d['tx']} lost {d['dropped_loss']} outage {d['dropped_outage']} "
                  f"dup {d['duplicated']} reordered {d['reordered']} delay {d['delay_ms']}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
