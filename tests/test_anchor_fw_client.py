"""Host-side protocol client, port discovery and the YAML settings schema (no hardware, fake serial and clock)."""
from types import SimpleNamespace

import pytest
import yaml
from hypothesis import given, strategies as st

from anchor_fw.client import (AnchorClient, AnchorProtocolError, AnchorReplyError, AnchorSettings, AnchorTimeout,
                              ChannelSettings, channel_fields, parse_reply, settings_mismatches)
from anchor_fw.discovery import DiscoveryError, list_anchors, resolve_port, select_anchor
from anchor_fw.settings_yaml import dump_document, dumps, loads, settings_from_data


class FakeClock:
    def __init__(self):
        self.t = 0.0

    def monotonic(self):
        return self.t

    def sleep(self, s):
        self.t += s


class FakeSerial:
    """Byte queue in, recorded writes out; ``responder(line) -> reply bytes`` plays the anchor."""

    def __init__(self, responder):
        self.responder = responder
        self.inbox = bytearray()
        self.written = []
        self.closed = False

    @property
    def in_waiting(self):
        return len(self.inbox)

    def read(self, n=1):
        out = bytes(self.inbox[:n])
        del self.inbox[:n]
        return out

    def write(self, data):
        self.written.append(data)
        for line in data.decode().splitlines():
            self.inbox.extend(self.responder(line))
        return len(data)

    def reset_input_buffer(self):
        self.inbox.clear()

    def close(self):
        self.closed = True


def _client(responder, **kw):
    clock = FakeClock()
    ser = FakeSerial(responder)
    c = AnchorClient("fake://", serial_factory=lambda port, **_: ser, sleep_fn=clock.sleep,
                     monotonic_fn=clock.monotonic, **kw)
    return c, ser, clock


def _req(line):
    return line.split()[0].split("=")[1]


def test_reply_matched_by_req_skipping_banners_and_stale_lines():
    def anchor(line):
        r = _req(line)
        return (b"READY proto=1 fw=1.0.0 source=flash outputs=on\r\nOK req=old proto=1\r\n"
                b"OK req=" + r.encode() + b" proto=1 fw=1.0.0 uid=ab\r\n")
    c, ser, _ = _client(anchor)
    assert c.identify()["uid"] == "ab"
    assert c.events == ["READY proto=1 fw=1.0.0 source=flash outputs=on"]
    assert ser.written[0].startswith(b"req=h1 ID")


def test_err_reply_raises_with_code_and_field():
    c, _, _ = _client(lambda line: f"ERR req={_req(line)} code=bad_value field=h_f_hz msg=must be 100..1000000 Hz\n"
                      .encode())
    with pytest.raises(AnchorReplyError) as e:
        c.set({"h_f_hz": "5"})
    assert e.value.code == "bad_value" and e.value.field == "h_f_hz" and "100..1000000" in e.value.msg


def test_timeout_carries_partial_and_retries_are_bounded():
    c, ser, clock = _client(lambda line: b"OK req=h1 pro", timeout_s=0.5, retries=2)
    with pytest.raises(AnchorTimeout) as e:
        c.get()
    assert "OK req=h1 pro" in str(e.value) and e.value.partial.startswith("OK req=h1")
    assert len(ser.written) == 3 and clock.t >= 1.5


def test_retry_after_a_lost_reply_succeeds():
    calls = []

    def flaky(line):
        calls.append(line)
        return b"" if len(calls) == 1 else f"OK req={_req(line)} outputs=on modulating=h\n".encode()
    c, _, _ = _client(flaky, timeout_s=0.2, retries=1)
    assert c.enable_outputs()["outputs"] == "on"
    assert len(calls) == 2


def test_reboot_is_never_resent():
    c, ser, _ = _client(lambda line: b"", timeout_s=0.2, retries=3)
    with pytest.raises(AnchorTimeout):
        c.reboot(wait=False)
    assert len(ser.written) == 1


def test_protocol_version_mismatch_is_reported():
    c, _, _ = _client(lambda line: f"OK req={_req(line)} proto=2 fw=9\n".encode())
    with pytest.raises(AnchorProtocolError, match="protocol"):
        c.identify()


@pytest.mark.parametrize("line, ok", [("OK req=3 a=1", True), ("svc> OK req=3 a=1", True),
                                      ("ERR req=3 code=bad_value field=x msg=no good at all", False)])
def test_parse_reply_forms(line, ok):
    r = parse_reply(line)
    assert r.ok is ok and r.req == "3"
    if not ok:
        assert r.fields == {"code": "bad_value", "field": "x", "msg": "no good at all"}


@pytest.mark.parametrize("line", ["OK", "ERR", "READY proto=1", "", "OK garbage", "ERR req=1 msg=x", ">>> "])
def test_parse_reply_rejects_non_replies(line):
    assert parse_reply(line) is None


@given(st.text(max_size=80))
def test_parse_reply_never_crashes(text):
    r = parse_reply(text)
    assert r is None or isinstance(r.fields, dict)


def test_channel_fields_validate_before_the_wire():
    assert channel_fields("H", f_hz=40000.0, duty=0.5, enabled=True) == {
        "h_f_hz": "40000", "h_duty": "0.5", "h_enabled": "1"}
    assert channel_fields("V", f_hz=66000.25)["v_f_hz"] == "66000.25"
    for kw, name in (({"f_hz": 50.0}, "h_f_hz"), ({"duty": 0.99}, "h_duty"), ({"f_hz": float("nan")}, "h_f_hz")):
        with pytest.raises(ValueError, match=name):
            channel_fields("H", **kw)


def _fields(h=40000, v=66000, active="1", saved="1"):
    return {"anchor_id": "1", "sysclk_hz": "auto", "h_f_hz": str(h), "h_duty": "0.500000", "h_enabled": "1",
            "v_f_hz": str(v), "v_duty": "0.500000", "v_enabled": "1", "active": active, "saved": saved}


def _status(h_hz="40000", v_hz="66000", outputs="on"):
    return {"outputs": outputs, "sysclk_hz": "118800000", "h_running": "1", "h_achieved_hz": h_hz,
            "v_running": "1", "v_achieved_hz": v_hz}


WANT = AnchorSettings(anchor_id=1, channels={"H": ChannelSettings(40000.0), "V": ChannelSettings(66000.0)})


def test_mismatches_cover_settings_flags_and_the_real_output():
    assert settings_mismatches(WANT, _fields(), _status()) == []
    assert "v_f_hz is 70000, want 66000" in settings_mismatches(WANT, _fields(v=70000), _status())
    assert any("not saved" in m for m in settings_mismatches(WANT, _fields(saved="0"), _status()))
    assert settings_mismatches(WANT, _fields(saved="0"), _status(), require_saved=False) == []
    assert any("outputs 66001.000" in m for m in settings_mismatches(WANT, _fields(), _status(v_hz="66001")))


def test_verify_retries_until_confirmed_then_gives_up_on_timeout():
    state = {"n": 0}

    def anchor(line):
        r = _req(line)
        verb = line.split()[1]
        if verb == "GET":
            state["n"] += 1
            f = _fields(v=66000 if state["n"] >= 3 else 70000)
        else:
            f = _status()
        return ("OK req=" + r + " " + " ".join(f"{k}={v}" for k, v in f.items()) + "\n").encode()
    c, _, clock = _client(anchor)
    res = c.verify(WANT, timeout_s=5, interval_s=0.5)
    assert res.confirmed and res.attempts == 3
    state["n"] = -100
    res = c.verify(WANT, timeout_s=2, interval_s=0.5)
    assert not res.confirmed and res.mismatches and res.attempts <= 5


def _ports(*specs):
    return lambda: [SimpleNamespace(device=d, vid=v, pid=p, serial_number=sn, description="Board CDC",
                                    location="1-1") for d, v, p, sn in specs]


def test_discovery_matches_vid_pid_and_refuses_to_guess():
    ports = _ports(("/dev/ttyACM1", 0x2E8A, 0x0005, "E661A"), ("/dev/ttyACM0", 0x2E8A, 0x0005, "E661B"),
                   ("/dev/ttyUSB0", 0x058B, 0x0058, "P2G"))
    assert [a.device for a in list_anchors(comports_fn=ports)] == ["/dev/ttyACM0", "/dev/ttyACM1"]
    with pytest.raises(DiscoveryError, match="2 anchors.*ttyACM0.*E661B.*ttyACM1"):
        select_anchor(comports_fn=ports)
    assert select_anchor(serial_number="e661a", comports_fn=ports).device == "/dev/ttyACM1"
    assert resolve_port("serial:E661B", comports_fn=ports) == "/dev/ttyACM0"
    assert resolve_port("/dev/pts/4", comports_fn=ports) == "/dev/pts/4"
    with pytest.raises(DiscoveryError, match="no anchor"):
        resolve_port("auto", comports_fn=_ports())
    assert [a.device for a in list_anchors(vid=0x058B, pid=0x0058, comports_fn=ports)] == ["/dev/ttyUSB0"]
    with pytest.raises(ValueError, match="vid"):
        list_anchors(vid=0x1FFFF, comports_fn=ports)


def test_yaml_dump_apply_roundtrip_reads_only_settings():
    status = {**_status(), "source": "flash", "saved": "1", "active": "1", "uptime_ms": "12",
              "h_achieved_duty": "0.5", "h_exact": "1"}
    doc = dump_document(WANT, status, {"proto": "1", "uid": "e661", "fw": "1.0.0"}, port="/dev/ttyACM0",
                        tool="mifly test")
    text = dumps(doc)
    data = yaml.safe_load(text)
    assert data["source"]["port"] == "/dev/ttyACM0" and data["source"]["dumped_at"].endswith("Z")
    assert data["status"]["channels"]["H"]["achieved_hz"] == 40000.0
    assert loads(text) == WANT
    data["status"] = "anything: apply ignores status"
    assert settings_from_data(data) == WANT


@pytest.mark.parametrize("mutate, message", [
    (lambda d: d["settings"]["channels"]["H"].update(f_hz="fast"), "settings.channels.H.f_hz"),
    (lambda d: d["settings"]["channels"]["V"].update(duty=2.0), "v_duty"),
    (lambda d: d["settings"]["channels"].update(X={"f_hz": 1}), "settings.channels.X"),
    (lambda d: d["settings"].update(colour=1), "unknown key"),
    (lambda d: d.update(anchor_protocol_version=7), "anchor_protocol_version"),
    (lambda d: d["settings"]["channels"]["H"].update(enabled="yes"), "enabled"),
    (lambda d: d.pop("settings"), "settings"),
])
def test_yaml_errors_name_the_key(mutate, message):
    data = yaml.safe_load(dumps(dump_document(WANT, _status(), {"proto": "1"}, port="p", tool="t")))
    mutate(data)
    with pytest.raises(ValueError, match=message):
        settings_from_data(data)


def test_yaml_syntax_error_is_one_line():
    with pytest.raises(ValueError, match="not valid YAML") as e:
        loads("settings: [unclosed")
    assert "\n" not in str(e.value)


def test_garbled_status_text_never_raises_in_the_dump():
    doc = dump_document(WANT, {"h_achieved_hz": "zz", "uptime_ms": "1e", "sysclk_hz": None}, {"proto": "?"},
                        port="p", tool="t")
    assert doc["status"]["channels"]["H"]["achieved_hz"] is None and doc["status"]["uptime_ms"] is None
    assert doc["anchor_protocol_version"] is None
    assert loads(dumps({**doc, "anchor_protocol_version": 1})) == WANT


def test_a_radar_port_is_refused_before_any_anchor_command_is_sent(tmp_path):
    """Anchor commands on a Position2Go's port would leave the radar deaf for 10 s: refuse the port instead."""
    from types import SimpleNamespace

    from anchor_fw.discovery import DiscoveryError, resolve_port
    radar = tmp_path / "ttyACM0"
    radar.write_text("")
    link = tmp_path / "by-id-radar"
    link.symlink_to(radar)
    ports = [SimpleNamespace(device=str(radar), vid=0x058B, pid=0x0058, serial_number="R1"),
             SimpleNamespace(device=str(tmp_path / "ttyACM1"), vid=0x2E8A, pid=0x0005, serial_number="A1")]
    for given in (str(radar), str(link)):
        with pytest.raises(DiscoveryError, match="is an Infineon Position2Go radar, not an anchor"):
            resolve_port(given, comports_fn=lambda: ports)
    assert resolve_port(str(tmp_path / "ttyACM1"), comports_fn=lambda: ports) == str(tmp_path / "ttyACM1")
    assert resolve_port("loop://", comports_fn=lambda: ports) == "loop://"
