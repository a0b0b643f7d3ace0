"""companion.base.security: key loading, signing on pymavlink MAVLink objects, allowlists."""
import logging
import os
import struct

import pytest
from pymavlink.dialects.v20 import common as mavlink

from companion.base import security as sec


class _Buf:
    def __init__(self):
        self.frames = []

    def write(self, b):
        self.frames.append(bytes(b))


def _pair(key_tx=None, key_rx=None, sys_tx=255, comp_tx=190):
    tx_out = _Buf()
    tx = mavlink.MAVLink(tx_out, srcSystem=sys_tx, srcComponent=comp_tx)
    rx = mavlink.MAVLink(_Buf(), srcSystem=1, srcComponent=1)
    rx.robust_parsing = True
    g_tx = sec.setup_signing(tx, key_tx) if key_tx else None
    g_rx = sec.setup_signing(rx, key_rx) if key_rx else None
    return tx, tx_out, rx, g_tx, g_rx


def _feed(rx, frames):
    out = []
    for f in frames:
        out.extend(rx.parse_buffer(f) or [])
    return out


KEY = bytes(range(1, 33))
OTHER = bytes(range(101, 133))


# ------------------------------------------------------------------ keys
def test_parse_key_formats_and_errors():
    assert sec.parse_key(KEY.hex()) == KEY
    assert sec.parse_key("0x" + KEY.hex().upper() + "\n") == KEY
    spaced = " ".join(KEY.hex()[i:i + 8] for i in range(0, 64, 8))
    assert sec.parse_key(spaced) == KEY
    assert sec.parse_key(KEY) == KEY  # 32 raw bytes
    with pytest.raises(sec.SigningKeyError, match="62 hex digits"):
        sec.parse_key(KEY.hex()[:-2])
    with pytest.raises(sec.SigningKeyError, match="neither"):
        sec.parse_key(b"\x00\x01" * 20)
    with pytest.raises(sec.SigningKeyError, match="all-zero"):
        sec.parse_key("00" * 32)


def test_key_never_shows_itself(caplog):
    k = sec.SigningKey(KEY)
    for text in (repr(k), str(k), f"{k}", "%s" % (k,)):
        assert KEY.hex() not in text and "fingerprint" in text
    assert len(k.fingerprint) == 8 and bytes(k).hex() == KEY.hex()


def test_key_file_modes_env_and_generate(tmp_path, monkeypatch, caplog):
    p = tmp_path / "mav.key"
    p.write_text(KEY.hex() + "\n")
    os.chmod(p, 0o644)
    with pytest.raises(sec.SigningKeyError, match="chmod 600"):
        sec.load_key_file(p)
    with caplog.at_level(logging.INFO, logger="companion.base.security"):
        assert sec.load_key_file(p, allow_insecure=True) == KEY
    assert "accessible by group/others" in caplog.text
    os.chmod(p, 0o600)
    with caplog.at_level(logging.DEBUG, logger="companion.base.security"):
        assert sec.load_key(file=p) == KEY
    assert KEY.hex() not in caplog.text
    with pytest.raises(sec.SigningKeyError, match="no such key file"):
        sec.load_key_file(tmp_path / "missing.key")
    monkeypatch.setenv("TEST_MAV_KEY", KEY.hex())
    assert sec.load_key(env="TEST_MAV_KEY") == KEY
    monkeypatch.setenv("TEST_MAV_KEY", "abc")
    with pytest.raises(sec.SigningKeyError, match="TEST_MAV_KEY"):
        sec.load_key_env("TEST_MAV_KEY")
    monkeypatch.delenv("TEST_MAV_KEY")
    with pytest.raises(sec.SigningKeyError, match="not set"):
        sec.load_key_env("TEST_MAV_KEY")
    with pytest.raises(sec.SigningKeyError, match="not both"):
        sec.load_key(file=p, env="X")
    assert sec.load_key() is None
    g = tmp_path / "new.key"
    k = sec.generate_key_file(g)
    assert os.stat(g).st_mode & 0o777 == 0o600 and sec.load_key_file(g) == k
    assert sec.main(["fingerprint", str(g)]) == 0


# ------------------------------------------------------------------ signing
def test_signed_accepted_unsigned_rejected_except_heartbeat():
    tx, out, rx, _, g = _pair(KEY, KEY)
    tx.heartbeat_send(18, 8, 0, 0, 0)
    tx.command_long_send(1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0)
    msgs = _feed(rx, out.frames)
    assert [m.get_type() for m in msgs] == ["HEARTBEAT", "COMMAND_LONG"]
    assert all(m.get_signed() for m in msgs)
    # an unsigned sender: its heartbeat and radio status pass, its command does not
    u, uout, _, _, _ = _pair()
    u.heartbeat_send(18, 8, 0, 0, 0)
    u.radio_status_send(1, 2, 3, 4, 5, 6, 7)
    u.command_long_send(1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0)
    u.set_actuator_control_target_send(0, 0, 1, 1, [1.0] * 8)
    msgs = _feed(rx, uout.frames)
    types = [m.get_type() for m in msgs]
    assert types == ["HEARTBEAT", "RADIO_STATUS", "BAD_DATA", "BAD_DATA"]
    assert all(sec.is_signature_rejection(m) for m in msgs[2:])
    assert sec.frame_sender(msgs[2].data)[:3] == (255, 190, 76)
    assert g.counters["allowed_unsigned"] == 2 and g.counters["rejected_unsigned"] == 2
    assert g.rejected_by_msgid == {76: 1, 139: 1}


def test_wrong_key_rejected_and_counted_as_bad_signature():
    tx, out, rx, _, g = _pair(OTHER, KEY)
    tx.heartbeat_send(18, 8, 0, 0, 0)
    tx.command_long_send(1, 1, 176, 0, 1, 6, 0, 0, 0, 0, 0)
    msgs = _feed(rx, out.frames)
    assert [m.get_type() for m in msgs] == ["HEARTBEAT", "BAD_DATA"]
    assert g.counters["rejected_bad_signature"] == 1 and g.counters["allowed_bad_signature"] == 1
    assert g.counters["rejected_unsigned"] == 0 and g.rejected == 1


def test_replay_rejected():
    tx, out, rx, _, g = _pair(KEY, KEY)
    tx.command_long_send(1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0)
    assert _feed(rx, out.frames)[0].get_type() == "COMMAND_LONG"
    m = _feed(rx, out.frames)[0]  # the same frame again
    assert sec.is_signature_rejection(m)
    assert g.counters["replayed"] == 1 and g.counters["rejected_bad_signature"] == 1


def _forged_max_timestamp(frame: bytes) -> bytes:
    """The victim's frame with the timestamp set to 2**48 - 1 and a garbage signature."""
    b = bytearray(frame)
    b[-12:-6] = struct.pack("<IH", 0xFFFFFFFF, 0xFFFF)
    b[-6:] = b"\x00" * 6
    return bytes(b)


def test_forged_timestamp_cannot_lock_out_a_stream():
    """pymavlink 2.4.50 stores the timestamp before checking the HMAC; ours checks first."""
    tx, out, rx, _, g = _pair(KEY, KEY)
    tx.heartbeat_send(18, 8, 0, 0, 0)
    _feed(rx, out.frames)
    out.frames.clear()
    tx.command_long_send(1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0)
    forged = _forged_max_timestamp(out.frames[0])
    assert sec.is_signature_rejection(_feed(rx, [forged])[0])
    out.frames.clear()
    tx.command_long_send(1, 1, 400, 0, 0, 0, 0, 0, 0, 0, 0)
    msgs = _feed(rx, out.frames)
    assert msgs[0].get_type() == "COMMAND_LONG"  # the genuine stream still gets through


def test_stock_pymavlink_lockout_documented():
    """The stock check (no fix installed) is vulnerable; skip if a future pymavlink fixed it."""
    tx, out, _, _, _ = _pair(KEY)
    rx = mavlink.MAVLink(_Buf(), 1, 1)
    rx.robust_parsing = True
    rx.signing.secret_key = KEY
    rx.signing.allow_unsigned_callback = lambda mav, mid: mid == 0
    tx.command_long_send(1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0)
    _feed(rx, [_forged_max_timestamp(out.frames[0])])
    out.frames.clear()
    tx.command_long_send(1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0)
    m = _feed(rx, out.frames)[0]
    if m.get_type() == "COMMAND_LONG":
        pytest.skip("this pymavlink checks the HMAC before storing the timestamp")
    assert sec.is_signature_rejection(m)


def test_stream_table_bounded():
    rx = mavlink.MAVLink(_Buf(), 1, 1)
    rx.robust_parsing = True
    sec.setup_signing(rx, KEY)
    for s in range(40):
        for c in range(40):
            tx = mavlink.MAVLink(_Buf(), s, c)
            sec.setup_signing(tx, KEY, link_id=s % 7)
            tx.heartbeat_send(18, 8, 0, 0, 0)
            _feed(rx, tx.file.frames)
    assert len(rx.signing.stream_timestamps) <= sec.MAX_STREAMS


# ------------------------------------------------------------------ allowlists / policy
def test_allowlist():
    a = sec.Allowlist.parse(["255:190", "1:*", "*:42", "7"])
    assert a.enabled and str(a) == "255:190,1:*,*:42,7:*"
    assert a.allows(255, 190) and a.allows(1, 99) and a.allows(3, 42) and a.allows(7, 0)
    assert not a.allows(255, 1) and not a.allows(2, 1)
    assert sec.Allowlist.parse("").allows(9, 9) and not sec.Allowlist.parse(None).enabled
    for bad in ("300:1", "a:b", "1:-1"):
        with pytest.raises(ValueError, match="allowlist entry"):
            sec.Allowlist.parse(bad)


def test_link_policy(caplog):
    rx = mavlink.MAVLink(_Buf(), 1, 1)
    rx.robust_parsing = True
    pol = sec.LinkPolicy(KEY, sec.Allowlist.parse("255:190"), name="test").attach(rx)
    good = mavlink.MAVLink(_Buf(), 255, 190)
    sec.setup_signing(good, KEY)
    other = mavlink.MAVLink(_Buf(), 42, 1)
    sec.setup_signing(other, KEY)
    rogue = mavlink.MAVLink(_Buf(), 255, 190)  # spoofs the companion's ids, has no key
    for m in (good, other, rogue):
        m.command_long_send(1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0)
    with caplog.at_level(logging.WARNING, logger="companion.base.security"):
        res = [pol.accept(m) for src in (good, other, rogue) for m in _feed(rx, src.file.frames)]
    assert res == [True, False, False]
    st = pol.stats()
    assert st["allowlist_rejected"] == 1 and st["signing_rejected_unsigned"] == 1
    assert "not on allowlist" in caplog.text and "unsigned message id 76 from 255/190" in caplog.text
    assert KEY.hex() not in caplog.text
