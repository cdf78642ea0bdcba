"""The CLI side of link security and of running against emulators: `mifly mavlink keygen`, `--mavlink-key` on
`run` / `calibrate guide` / `rehearse` / `fc emulate`, `mifly fc emulate` with `mifly run` against `mifly radar
emulate` boards (the README's example), `run`'s refusals before any port is opened (one port twice, an anchor file
`anchor apply` refuses, an unusable key file), `run` with no flight controller (exit 13), `rehearse` interrupted
(exit 130, recording readable), and the key in no output, log, JSON or recording.

Waits are on events (a line printed, a message counted) with timeouts; no sleeps.
"""
from __future__ import annotations

import json
import os
import signal
import stat
import subprocess
import sys
import threading
import time

import pytest
import yaml

from mifly.cli.main import main
from mifly.field.mavlink.signing import load_key, write_key_file

MIFLY = [sys.executable, "-c", "from mifly.cli.main import main; main()"]
KEY = bytes(range(7, 39))


def run(argv, capsys):
    with pytest.raises(SystemExit) as exc:
        main(argv)
    out = capsys.readouterr()
    return exc.value.code, out.out, out.err


def _key_file(tmp_path, key=KEY, mode=0o600):
    path = tmp_path / "fc.key"
    write_key_file(str(path), key)
    os.chmod(path, mode)
    return str(path)


def _secret_forms(key: bytes) -> list[str]:
    """Every way the key could leak as text: hex (both cases), its byte list, its repr, base64."""
    import base64
    return [key.hex(), key.hex().upper(), str(list(key)), repr(key), base64.b64encode(key).decode(),
            key.hex()[:16]]


def _no_key_in(text: str, key: bytes = KEY) -> None:
    for form in _secret_forms(key):
        assert form not in text, f"the key leaked as {form[:6]}…"


class Proc:
    """A `mifly` subprocess whose stdout/stderr lines are collected by reader threads and waited for."""

    def __init__(self, args):
        self.p = subprocess.Popen(MIFLY + args, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                                  stdin=subprocess.DEVNULL)
        self.out: list[str] = []
        self.err: list[str] = []
        self._cv = threading.Condition()
        self._readers = [threading.Thread(target=self._read, args=(pipe, store), daemon=True)
                         for pipe, store in ((self.p.stdout, self.out), (self.p.stderr, self.err))]
        for t in self._readers:
            t.start()

    def _read(self, pipe, store):
        for ln in pipe:
            with self._cv:
                store.append(ln.rstrip("\n"))
                self._cv.notify_all()
        with self._cv:
            self._cv.notify_all()

    def line(self, stream: str, predicate, timeout_s: float) -> str:
        """The first line of ``stream`` ("out"/"err") for which ``predicate(line)`` holds, waited for."""
        store = self.out if stream == "out" else self.err
        found = []

        def check():
            found[:] = [ln for ln in store if predicate(ln)][:1]
            return bool(found) or self.p.poll() is not None

        with self._cv:
            self._cv.wait_for(check, timeout=timeout_s)
        if not found:
            raise AssertionError(f"no matching line on std{stream} within {timeout_s} s: {store[-5:]}")
        return found[0]

    def finish(self, sig=None, timeout_s: float = 30.0) -> int:
        if sig is not None and self.p.poll() is None:
            self.p.send_signal(sig)
        code = self.p.wait(timeout=timeout_s)
        for t in self._readers:
            t.join(timeout_s)
        return code

    def kill(self):
        if self.p.poll() is None:
            self.p.kill()
            self.p.wait()


# ---------------------------------------------------------------------------------------------------- keygen
def test_keygen_writes_an_owner_only_key_and_never_prints_it(tmp_path, capsys):
    path = tmp_path / "k"
    code, out, err = run(["mavlink", "keygen", "-o", str(path)], capsys)
    assert code == 0 and out == "" and "mode 0600" in err
    assert stat.S_IMODE(os.stat(path).st_mode) == 0o600
    key = load_key(str(path))
    _no_key_in(out + err, key)
    code, out, err = run(["mavlink", "keygen", "-o", str(path)], capsys)
    assert code == 2 and err.strip() == f"mifly: error: -o {path} exists: choose another file or pass --overwrite"
    code, out, err = run(["mavlink", "keygen", "-o", str(path), "--overwrite"], capsys)
    assert code == 0 and load_key(str(path)) != key
    code, out, err = run(["mavlink", "keygen", "-o", "-"], capsys)
    assert code == 2 and "never printed" in err and out == ""


# ------------------------------------------------------------------------------- refusals before any port opens
def test_run_refuses_one_port_for_both_radars_at_once(tmp_path, capsys):
    t = time.monotonic()
    code, out, err = run(["run", "--radar-h", "/dev/mifly-none", "--radar-v", "/dev/mifly-none", "--mavlink",
                          "udpout:127.0.0.1:9", "--anchor-h-hz", "40000", "--anchor-v-hz", "66000",
                          "--anchor-heading-deg", "0"], capsys)
    assert code == 2 and time.monotonic() - t < 2.0
    assert err.strip() == ("mifly: usage error: Invalid value for --radar-v: port /dev/mifly-none given for two "
                           "radars (--radar-h is the same board) (see 'mifly run --help')")
    link = tmp_path / "alias"
    os.symlink("/dev/null", link)                     # two paths to one device node
    code, out, err = run(["run", "--radar-h", "/dev/null", "--radar-v", str(link), "--mavlink", "udpout:127.0.0.1:9",
                          "--anchor-h-hz", "40000", "--anchor-v-hz", "66000", "--anchor-heading-deg", "0"], capsys)
    assert code == 2 and "given for two radars" in err


def test_run_refuses_an_anchor_file_that_anchor_apply_refuses(tmp_path, capsys):
    anchor = tmp_path / "same.yaml"
    anchor.write_text(yaml.safe_dump({"anchor_protocol_version": 1, "settings": {"anchor_id": 1, "channels": {
        "H": {"f_hz": 40000.0, "duty": 0.5, "enabled": True}, "V": {"f_hz": 40000.0, "duty": 0.5, "enabled": True}}}}))
    code, out, err = run(["run", "--radar-h", "/dev/mifly-h", "--radar-v", "/dev/mifly-v", "--mavlink",
                          "udpout:127.0.0.1:9", "--anchor", str(anchor), "--anchor-heading-deg", "0"], capsys)
    assert code == 2 and len(err.strip().splitlines()) == 1, err
    assert err.startswith(f"mifly: error: {anchor}: the frequency planner rejects H 40000 Hz / V 40000 Hz, as "
                          "`mifly anchor apply` does: ")


@pytest.mark.parametrize("cmd", [
    ["run", "--radar-h", "/dev/mifly-h", "--radar-v", "/dev/mifly-v", "--mavlink", "udpout:127.0.0.1:9",
     "--anchor-h-hz", "40000", "--anchor-v-hz", "66000", "--anchor-heading-deg", "0"],
    ["calibrate", "guide", "--radar-h", "/dev/mifly-h", "--radar-v", "/dev/mifly-v", "--mavlink",
     "udpout:127.0.0.1:9", "-o", "x.yaml", "--lever-arm", "H=0,0,0", "--lever-arm", "V=0,0,0",
     "--anchor-h-hz", "40000", "--anchor-v-hz", "66000"],
    ["rehearse", "--seconds", "2"],
    ["fc", "emulate", "--port", "0", "--seconds", "1"],
])
def test_an_open_key_file_is_refused_without_the_key(tmp_path, capsys, cmd):
    key = _key_file(tmp_path, mode=0o640)
    code, out, err = run(cmd + ["--mavlink-key", key], capsys)
    assert code == 2 and out == ""
    assert err.strip() == (f"mifly: error: --mavlink-key: key file {key} is accessible by group or others (mode 0640)"
                           f": a signing key must be readable by its owner only — chmod 600 {key}")
    _no_key_in(err)


def test_target_component_alone_is_a_usage_error(capsys):
    code, out, err = run(["run", "--radar-h", "/dev/mifly-h", "--radar-v", "/dev/mifly-v", "--mavlink",
                          "udpout:127.0.0.1:9", "--anchor-h-hz", "40000", "--anchor-v-hz", "66000",
                          "--anchor-heading-deg", "0", "--target-component", "1"], capsys)
    assert code == 2 and "--target-component needs --target-system" in err


# ------------------------------------------------------------------------- fc emulate, run against the emulators
def _radar_emulators():
    radars = Proc(["radar", "emulate", "--count", "2"])
    try:
        radars.line("out", lambda _: len([x for x in radars.out if x.startswith("/")]) >= 2, 60.0)
    except AssertionError:
        radars.kill()
        raise
    return radars, [x for x in radars.out if x.startswith("/")][:2]


def test_readme_example_signed_run_against_radar_and_fc_emulators(tmp_path):
    key = _key_file(tmp_path)
    rec = tmp_path / "flight.mcap"
    radars, ports = _radar_emulators()
    fc = Proc(["fc", "emulate", "--port", "0", "--mavlink-key", key])
    try:
        url = fc.line("out", lambda s: s.startswith("udpout:"), 30.0)
        runner = Proc(["run", "--radar-h", ports[0], "--radar-v", ports[1], "--mavlink", url, "--anchor-h-hz",
                       "40000", "--anchor-v-hz", "66000", "--anchor-heading-deg", "35", "--frame-interval-ms",
                       "100", "--seconds", "3", "--mavlink-key", key, "--record", str(rec), "--json", "-v"])
        code = runner.finish(timeout_s=60.0)
        assert code in (0, 12), runner.err[-5:]   # 12: a loaded machine fell behind (the summary comes first)
        s = json.loads(runner.out[-1])
        assert s["sent"] > 0 and s["mavlink"]["signing"] and s["mavlink"]["link_id"] == 0
        assert s["mavlink"]["fc"] == [1, 1] and s["mavlink"]["fc_link_id"] == 1
        assert s["mavlink"]["refused_total"] == 0
        assert s["ekf2_ev_delay_ms"]["after"] == 0.0 and s["ekf2_ev_delay_ms"]["before_px4_timesync_converged"] > 0
        assert fc.finish(signal.SIGTERM) == 0
        assert any(f"{s['sent']} poses received" in ln for ln in fc.err), fc.err
        assert not any("refused" in ln for ln in fc.err)
    finally:
        fc.kill()
        radars.finish(signal.SIGTERM)
        radars.kill()
    from mifly.flight_recording import FlightRecordingReader

    r = FlightRecordingReader(str(rec))
    assert r.metadata()["mavlink_signing"] == {"enabled": True, "link_id": 0}
    assert any(e["kind"] == "mavlink-signing" and e["detail"] == "on, link id 0" for e in r.events())
    text = "\n".join(runner.out + runner.err + fc.out + fc.err)
    _no_key_in(text)
    raw = rec.read_bytes()
    for form in _secret_forms(KEY):
        assert form.encode() not in raw
    assert KEY not in raw


def test_run_with_no_flight_controller_ends_with_a_warning_and_exit_13(tmp_path):
    import socket
    quiet = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    quiet.bind(("127.0.0.1", 0))          # a port nobody answers on
    port = quiet.getsockname()[1]
    radars, ports = _radar_emulators()
    try:
        runner = Proc(["run", "--radar-h", ports[0], "--radar-v", ports[1], "--mavlink",
                       f"udpout:127.0.0.1:{quiet.getsockname()[1]}", "--anchor-h-hz", "40000", "--anchor-v-hz",
                       "66000", "--anchor-heading-deg", "35", "--frame-interval-ms", "100", "--seconds", "1"])
        code = runner.finish(timeout_s=60.0)
    finally:
        radars.finish(signal.SIGTERM)
        radars.kill()
        quiet.close()
    assert code == 13, runner.err[-5:]
    assert runner.out and runner.out[0].startswith("0 fixes from")
    assert runner.err[-1] == (f"mifly: error: no flight controller was heard on udpout:127.0.0.1:{port}: nothing "
                              "was sent; check --mavlink, the wiring")


def test_fc_emulate_refuses_an_unsigned_companion(tmp_path):
    from mifly.field.mavlink.link import FlightControllerLink

    key = _key_file(tmp_path)
    fc = Proc(["fc", "emulate", "--port", "0", "--mavlink-key", key, "--json"])
    try:
        url = fc.line("out", lambda s: s.startswith("udpout:"), 30.0)
        link = FlightControllerLink(url, heading_deg=35.0, heartbeat_period_s=0.1).start()         # no key
        try:
            assert link.wait_for(lambda s: s["tx"] >= 3, 10.0)
        finally:
            link.stop()
        assert fc.finish(signal.SIGTERM) == 0
    finally:
        fc.kill()
    s = json.loads(fc.out[-1])
    assert s["received"] == 0 and s["stats"]["rx_refused_signature"] >= 3 and s["stats"]["companion_heartbeats"] == 0
    assert any("refused for a missing or bad signature" in ln for ln in fc.err)


def test_fc_emulate_port_in_use_is_exit_10(capsys):
    import socket
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    try:
        code, out, err = run(["fc", "emulate", "--port", str(s.getsockname()[1]), "--seconds", "1"], capsys)
    finally:
        s.close()
    assert code == 10 and err.startswith("mifly: error: cannot listen on udp 127.0.0.1:") and "in use" in err


# -------------------------------------------------------------------------------------------------- rehearse
def test_rehearse_signed_is_as_accurate_as_unsigned(tmp_path, capsys):
    key = _key_file(tmp_path)
    rec = tmp_path / "signed.mcap"
    common = ["rehearse", "--seconds", "3", "--seed", "1", "--frame-interval-ms", "50", "--json"]
    code, out, err = run(common + ["--mavlink-key", key, "--record", str(rec)], capsys)
    assert code in (0, 12), err          # 12: a loaded machine fell behind (the summary is printed first)
    signed = json.loads(out)
    _no_key_in(out + err)
    code, out, err = run(common, capsys)
    assert code in (0, 12), err
    plain = json.loads(out)
    m = signed["mavlink"]
    assert m["signing"] and m["link_id"] == 0 and m["fc_link_id"] == 1 and m["refused_total"] == 0
    assert m["fc_refused_signature"] == 0
    assert not plain["mavlink"]["signing"] and plain["mavlink"]["link_id"] is None
    assert signed["sent"] > 0.6 * plain["sent"] and signed["stale_sent"] == 0
    p50s, p50u = signed["errors"]["3d"]["p50"], plain["errors"]["3d"]["p50"]
    assert p50s < 1.5 * p50u + 0.005, (p50s, p50u)
    raw = rec.read_bytes()
    assert KEY not in raw and not any(f.encode() in raw for f in _secret_forms(KEY))


def test_rehearse_interrupted_exits_130_with_a_readable_recording(tmp_path):
    from mifly.flight_recording import FlightRecordingReader

    rec = tmp_path / "cut.mcap"
    p = Proc(["rehearse", "--seconds", "60", "--frame-interval-ms", "100", "--record", str(rec)])
    try:
        p.line("err", lambda s: s.startswith("mifly: fixes ") and " sent 0," not in s, 90.0)
        code = p.finish(signal.SIGTERM, timeout_s=60.0)
    finally:
        p.kill()
    assert code == 130, p.err[-5:]
    assert p.err[-1] == "mifly: interrupted" and "Traceback" not in "\n".join(p.err)
    assert p.out and " poses sent of " in p.out[0]
    r = FlightRecordingReader(str(rec))
    assert len(r.fixes()) > 0


# ------------------------------------------------------------------------------------------------ install-key
def test_install_key_on_an_emulated_autopilot_and_confirm_it(tmp_path, capsys):
    from mifly.field.mavlink.emulated_fc import EmulatedFlightController
    from mifly.sim import trajectory_2d

    key = _key_file(tmp_path)
    fc = EmulatedFlightController(trajectory_2d(seed=3, duration_s=30.0), heading_deg=35.0).start()
    try:
        assert not fc.signing
        code, out, err = run(["mavlink", "install-key", "--mavlink", fc.url_for_companion, "--mavlink-key", key,
                              "--wait-s", "5"], capsys)
        assert code == 0, err
        assert fc.signing and fc.stats()["setup_signing"] >= 1
        assert err.strip() == (f"signing key installed on autopilot 1/1: it signs with it (its link id 1); give "
                               f"--mavlink-key {key} to mifly run")
        _no_key_in(out + err)
        code, out, err = run(["mavlink", "install-key", "--mavlink", fc.url_for_companion, "--mavlink-key", key,
                              "--wait-s", "5"], capsys)
        assert code == 0 and "already signs with this key" in err and fc.stats()["setup_signing"] <= 3
        other = tmp_path / "other.key"
        write_key_file(str(other), bytes(range(60, 92)))
        code, out, err = run(["mavlink", "install-key", "--mavlink", fc.url_for_companion, "--mavlink-key",
                              str(other), "--wait-s", "1"], capsys)
        assert code == 14 and "already has a key ignores unsigned messages" in err
        assert fc.signing and fc.stats()["rx_refused_signature"] > 0
    finally:
        fc.stop()


def test_calibrate_guide_signs_its_link(tmp_path):
    """guide_session with a key: the link to a signed autopilot comes up signed (the technician then stops at the
    first prompt); with another key on the autopilot, the guide says nothing was heard and names what it refused."""
    import click

    from mifly.cli.calibrate import guide_session
    from mifly.cli.errors import CliError
    from mifly.field.mavlink.emulated_fc import EmulatedFlightController
    from mifly.sim import trajectory_2d
    from radar_hal.emulator import Position2GoEmulator
    from radar_hal.pty_server import PtyServer

    from calibration.bench import DRONE_LEVER_ARMS_M, PROCEDURE

    servers = {n: PtyServer(Position2GoEmulator(None, clock=time.monotonic, seed=i + 1)).start()
               for i, n in enumerate(("H", "V"))}

    def stop_at_prompt(text, type_):
        raise click.Abort()

    def session(fc, key, report):
        return guide_session(ports={n: s.device_path for n, s in servers.items()}, mavlink_url=fc.url_for_companion,
                             f_mod_hz={"H": 40e3, "V": 66e3}, lever_arm_m=DRONE_LEVER_ARMS_M,
                             out_path=str(tmp_path / "cal.yaml"), record_dir=str(tmp_path / "st"),
                             prompt=stop_at_prompt, confirm=lambda t, d: False, echo=lambda t: None,
                             stations=(PROCEDURE[1],), radar_kwargs={"timeout_s": 2.0}, wait_link_s=3.0,
                             signing_key=key, link_report=report, command=["mifly", "test"])
    try:
        with EmulatedFlightController(trajectory_2d(seed=1, duration_s=30.0), signing_key=KEY) as fc:
            report: dict = {}
            with pytest.raises(click.Abort):
                session(fc, KEY, report)
            assert report["signing"] and report["fc"] == [1, 1] and report["fc_link_id"] == 1
            assert report["refused_total"] == 0
            report = {}
            with pytest.raises(CliError) as e:
                session(fc, bytes(range(80, 112)), report)
            assert e.value.exit_code == 10 and "no heartbeat from the flight controller" in str(e.value)
            assert fc.stats()["rx_refused_signature"] > 0
    finally:
        for s in servers.values():
            s.close()


def test_rehearse_ctrl_c_to_the_whole_group_still_exits_130():
    """A terminal's Ctrl-C reaches the boards' and the flight controller's processes too: they ignore it and end
    when the rehearsal closes them, so the run still ends with its summary, `mifly: interrupted` and 130."""
    import os

    proc = subprocess.Popen(MIFLY + ["rehearse", "--seconds", "60", "--frame-interval-ms", "100", "--fc-process"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, stdin=subprocess.DEVNULL,
                            start_new_session=True)  # its own process group, as a shell gives a command
    err: list[str] = []
    cv = threading.Condition()

    def read():
        for ln in proc.stderr:
            with cv:
                err.append(ln.rstrip("\n"))
                cv.notify_all()
    threading.Thread(target=read, daemon=True).start()
    try:
        with cv:
            assert cv.wait_for(lambda: any(ln.startswith("mifly: fixes ") and " sent 0," not in ln for ln in err)
                               or proc.poll() is not None, timeout=90.0), err[-5:]
        os.killpg(proc.pid, signal.SIGINT)  # the whole group, boards and flight controller included
        proc.stdout.read()
        code = proc.wait(timeout=60.0)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
    with cv:
        cv.wait_for(lambda: err and err[-1] == "mifly: interrupted", timeout=10.0)
    assert code == 130, err[-5:]
    assert err[-1] == "mifly: interrupted" and "Traceback" not in "\n".join(err)
