"""sim_bridge.impair: the loopback UDP impairment proxy and its statistics."""
import json
import os
import socket
import struct
import subprocess
import sys
import threading
import time

import pytest

from sim_bridge.impair import Impairment, ImpairProxy
from companion.base.net import free_udp_port

PKT = struct.Struct("<Id")


class _Receiver:
    """Side B: collects (seq, t_sent, t_received); echoes back if asked."""

    def __init__(self, echo=False):
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 21)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.settimeout(0.05)
        self.port = self.sock.getsockname()[1]
        self.got = []
        self.echo = echo
        self._stop = threading.Event()
        self.t = threading.Thread(target=self._run, daemon=True)
        self.t.start()

    def _run(self):
        while not self._stop.is_set():
            try:
                data, addr = self.sock.recvfrom(2048)
            except socket.timeout:
                continue
            except OSError:
                return
            seq, ts = PKT.unpack(data[:PKT.size])
            self.got.append((seq, ts, time.monotonic()))
            if self.echo:
                self.sock.sendto(data, addr)

    def close(self):
        self._stop.set()
        self.t.join(2)
        self.sock.close()


def _send(px, n, gap_s=0.0, sock=None, start=0):
    s = sock or socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    for i in range(start, start + n):
        s.sendto(PKT.pack(i, time.monotonic()), ("127.0.0.1", px.listen[1]))
        if gap_s:
            time.sleep(gap_s)
        elif i % 200 == 199:
            time.sleep(0.002)  # let the proxy drain: loopback buffers are finite
    return s


def _settle(px, rx, expected_tx, timeout=30.0):  # generous: ends once all has passed
    t_end = time.monotonic() + timeout
    while time.monotonic() < t_end:
        st = px.stats()["a2b"]
        if st["rx"] >= expected_tx and px.stats()["queued"] == 0 and len(rx.got) >= st["tx"]:
            break
        time.sleep(0.02)
    time.sleep(0.05)
    return px.stats()


def _dropped_seqs(seed, n=2000, loss=0.1):
    rx = _Receiver()
    with ImpairProxy(0, ("127.0.0.1", rx.port), a2b=Impairment(loss=loss), seed=seed) as px:
        _send(px, n)
        st = _settle(px, rx, n)
    rx.close()
    got = {g[0] for g in rx.got}
    return set(range(n)) - got, st


def test_seeded_loss_rate_within_tolerance_and_repeatable():
    n, p = 4000, 0.1
    lost, st = _dropped_seqs(seed=3, n=n, loss=p)
    a = st["a2b"]
    assert a["rx"] == n and a["tx"] == n - a["dropped_loss"] == n - len(lost)
    sigma = (n * p * (1 - p)) ** 0.5
    assert abs(len(lost) - n * p) < 4 * sigma, len(lost)  # 0.1 +- 0.019
    assert abs(a["loss_rate"] - p) < 4 * sigma / n
    lost2, _ = _dropped_seqs(seed=3, n=n, loss=p)
    assert lost2 == lost  # same seed, same datagrams dropped
    lost3, _ = _dropped_seqs(seed=4, n=n, loss=p)
    assert lost3 != lost


def test_delays_within_bounds():
    rx = _Receiver()
    imp = Impairment(delay_ms=30.0, jitter_ms=10.0)
    with ImpairProxy(0, ("127.0.0.1", rx.port), a2b=imp, seed=1) as px:
        _send(px, 300, gap_s=0.001)
        st = _settle(px, rx, 300)
    rx.close()
    d = st["a2b"]["delay_ms"]
    assert 20.0 <= d["min"] < 22.0 and 38.0 < d["max"] <= 40.0 and 27.0 < d["mean"] < 33.0
    lat = sorted((tr - ts) * 1000 for _, ts, tr in rx.got)
    assert len(lat) == 300
    assert lat[0] >= 19.5  # never early (a loaded machine can only make them later)


def test_jitter_reorders_and_clean_link_does_not():
    rx = _Receiver()
    with ImpairProxy(0, ("127.0.0.1", rx.port), a2b=Impairment(jitter_ms=15.0, delay_ms=15.0), seed=2) as px:
        _send(px, 300, gap_s=0.0005)
        st = _settle(px, rx, 300)
    rx.close()
    seqs = [g[0] for g in rx.got]
    inversions = sum(1 for a, b in zip(seqs, seqs[1:]) if b < a)
    assert st["a2b"]["reordered"] > 10 and inversions > 10 and sorted(seqs) == list(range(300))
    rx = _Receiver()
    with ImpairProxy(0, ("127.0.0.1", rx.port), seed=2) as px:
        _send(px, 300)
        st = _settle(px, rx, 300)
    rx.close()
    assert [g[0] for g in rx.got] == list(range(300)) and st["a2b"]["reordered"] == 0


def test_reorder_holds_back_and_duplicates():
    rx = _Receiver()
    imp = Impairment(reorder=0.2, reorder_ms=15.0, duplicate=0.1)
    with ImpairProxy(0, ("127.0.0.1", rx.port), a2b=imp, seed=5) as px:
        _send(px, 1000, gap_s=0.0002)
        st = _settle(px, rx, 1000)
    rx.close()
    a = st["a2b"]
    assert 140 < a["held_back"] < 260 and 60 < a["duplicated"] < 140
    assert len(rx.got) == 1000 + a["duplicated"] and a["reordered"] > 50


def test_outages_drop_everything():
    """A scheduled outage and a manual one drop what arrives inside them. The windows keep 0.2 s
    (scheduled) and 1.2 s (manual) between a datagram's send time and the edge it must not cross,
    so a loaded machine that reads a datagram late does not move it to the other side."""
    rx = _Receiver()
    imp = Impairment(outages=((0.4, 0.6),))  # [0.4, 1.0) s after the start
    with ImpairProxy(0, ("127.0.0.1", rx.port), a2b=imp, seed=0) as px:
        t0 = px.t0
        s = _send(px, 1, gap_s=0)
        sent = []
        while time.monotonic() - t0 < 1.5:
            i = len(sent) + 1
            sent.append((i, time.monotonic() - t0))
            s.sendto(PKT.pack(i, time.monotonic()), ("127.0.0.1", px.listen[1]))
            time.sleep(0.002)
        # a manual outage now: nothing passes for 1.5 s, then the link is back
        px.outage(1.5)
        t1 = time.monotonic()
        k = len(sent) + 1
        while time.monotonic() - t1 < 0.3:
            s.sendto(PKT.pack(k, time.monotonic()), ("127.0.0.1", px.listen[1]))
            k += 1
            time.sleep(0.002)
        n_manual = k - len(sent) - 1
        time.sleep(max(0.0, t1 + 1.6 - time.monotonic()))  # past its end (later is harmless)
        s.sendto(PKT.pack(10**6, time.monotonic()), ("127.0.0.1", px.listen[1]))
        st = _settle(px, rx, k)
    rx.close()
    got = {g[0] for g in rx.got}
    inside = [i for i, t in sent if 0.45 < t < 0.8]
    outside = [i for i, t in sent if t < 0.2 or 1.0 <= t]
    assert inside and not (set(inside) & got)
    assert set(outside) <= got
    assert not (set(range(len(sent) + 1, k)) & got) and 10**6 in got
    assert st["a2b"]["dropped_outage"] >= len(inside) + n_manual


def test_random_outages_seeded_and_both_ways():
    imp = Impairment(outage_rate_hz=5.0, outage_s=0.05)
    rx = _Receiver(echo=True)
    with ImpairProxy(0, ("127.0.0.1", rx.port), b2a=imp, seed=9) as px:
        a = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        a.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 21)
        _send(px, 400, gap_s=0.002, sock=a)
        st = _settle(px, rx, 400)
        # every echo through the proxy (its b2a side has read them all and holds none back)
        t_end = time.monotonic() + 30.0
        while time.monotonic() < t_end:
            st = px.stats()
            if st["b2a"]["rx"] >= 400 and st["queued"] == 0:
                break
            time.sleep(0.02)
        a.settimeout(10.0)  # generous: each read ends as soon as its datagram is there
        back = 0
        while back < st["b2a"]["tx"]:
            a.recvfrom(2048)
            back += 1
        a.settimeout(0.2)
        with pytest.raises(socket.timeout):
            a.recvfrom(2048)  # and not one more
        a.close()
    rx.close()
    assert st["a2b"]["dropped_outage"] == 0 and st["b2a"]["dropped_outage"] > 0
    assert back == st["b2a"]["tx"] == 400 - st["b2a"]["dropped_outage"] and st["peer_a"] is not None
    # the Poisson schedule comes from the seed alone: equal in both directions, run to run
    from sim_bridge.impair import _Direction
    d1, d2 = _Direction("a2b", imp, 9, 0.0), _Direction("b2a", imp, 9, 0.0)
    s1 = [d1.in_outage(t / 100) for t in range(1000)]
    assert s1 == [d2.in_outage(t / 100) for t in range(1000)] and 0.1 < sum(s1) / 1000 < 0.4


def test_bounded_and_validated():
    with pytest.raises(ValueError):
        Impairment(loss=1.5)
    with pytest.raises(ValueError):
        Impairment(delay_ms=1e6)
    rx = _Receiver()
    # a delay longer than any load stretches the test: nothing leaves the queue while it fills
    with ImpairProxy(0, ("127.0.0.1", rx.port), a2b=Impairment(delay_ms=8000), max_queue=50) as px:
        _send(px, 200)
        t_end = time.monotonic() + 30.0
        while px.stats()["a2b"]["rx"] < 200 and time.monotonic() < t_end:
            time.sleep(0.02)
        st = px.stats()
    rx.close()
    assert st["queued"] <= 50 and st["a2b"]["dropped_overflow"] >= 100


def test_cli(tmp_path):
    env = dict(os.environ, PYTHONPATH=os.getcwd())
    h = subprocess.run([sys.executable, "-m", "sim_bridge.impair", "--help"], capture_output=True, text=True,
                       env=env, timeout=30)
    assert h.returncode == 0 and "--loss" in h.stdout and "--jitter-ms" in h.stdout and "--outage" in h.stdout
    rx = _Receiver()
    lp = free_udp_port()
    p = subprocess.Popen([sys.executable, "-m", "sim_bridge.impair", "--listen", str(lp), "--target",
                          f"127.0.0.1:{rx.port}", "--loss", "0.5", "--seed", "1", "--duration", "1.5", "--json"],
                         env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        assert "impair:" in p.stderr.readline()
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        for i in range(200):
            s.sendto(PKT.pack(i, time.monotonic()), ("127.0.0.1", lp))
        s.close()
        out, _ = p.communicate(timeout=15)
    finally:
        if p.poll() is None:
            p.kill()
        rx.close()
    st = json.loads(out)
    assert st["a2b"]["rx"] == 200 and 60 < st["a2b"]["dropped_loss"] < 140
    assert len(rx.got) == st["a2b"]["tx"]
