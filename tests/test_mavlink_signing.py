"""MAVLink 2 signing: the key file, the signature check by cause, and a forger on the link over loopback UDP.

Every wait is on an event (a counted message, a received pose) with a timeout; no sleeps. Randomness is seeded.
"""
import math
import os
import stat
import time

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st
from pymavlink.dialects.v20 import common as mavlink2

from mifly.field.mavlink.emulated_fc import EmulatedFlightController
from mifly.field.mavlink.link import FlightControllerLink
from mifly.field.mavlink.signing import (KeyFileError, SignatureCheck, format_key_text, load_key, new_key,
                                         parse_key_text, signature_fields, signing_timestamp, write_key_file)
from mifly.sim import trajectory_2d

KEY = bytes(range(1, 33))
OTHER_KEY = bytes(range(101, 133))
TIMEOUT = 5.0
HEADING = 35.0


def _packer(key=None, link_id=1, system=1, component=1, timestamp=None):
    mav = mavlink2.MAVLink(None, srcSystem=system, srcComponent=component)
    if key is not None:
        mav.signing.secret_key = key
        mav.signing.link_id = link_id
        mav.signing.sign_outgoing = True
        mav.signing.timestamp = signing_timestamp() if timestamp is None else timestamp
    return mav


def _attitude_msg(t_ms=1000, q=(1.0, 0.0, 0.0, 0.0)):
    return mavlink2.MAVLink_attitude_quaternion_message(t_ms, *q, 0.0, 0.0, 0.0, [0, 0, 0, 0])


# ---------------------------------------------------------------------------------------------------- key file
def test_keygen_file_roundtrip_and_mode(tmp_path):
    path = tmp_path / "fc.key"
    key = new_key()
    write_key_file(str(path), key)
    assert stat.S_IMODE(os.stat(path).st_mode) == 0o600
    assert load_key(str(path)) == key
    with pytest.raises(KeyFileError, match="exists: choose another file or pass --overwrite"):
        write_key_file(str(path), new_key())
    key2 = new_key()
    write_key_file(str(path), key2, overwrite=True)
    assert load_key(str(path)) == key2 and stat.S_IMODE(os.stat(path).st_mode) == 0o600
    assert [p.name for p in tmp_path.iterdir()] == ["fc.key"]       # no temporary left behind


def test_new_keys_differ():
    assert len({new_key() for _ in range(8)}) == 8


@pytest.mark.parametrize("mode", [0o640, 0o604, 0o620, 0o602, 0o660, 0o644])
def test_a_key_file_others_can_access_is_refused(tmp_path, mode):
    path = tmp_path / "fc.key"
    write_key_file(str(path), KEY)
    os.chmod(path, mode)
    with pytest.raises(KeyFileError, match=f"accessible by group or others \\(mode {mode:04o}\\).*chmod 600") as e:
        load_key(str(path))
    assert KEY.hex() not in str(e.value)


@pytest.mark.parametrize("text, match", [
    ("", "holds no key"),
    ("# only a comment\n", "holds no key"),
    ("00" * 32 + "\n", "all-zero key"),
    ("ab" * 31 + "\n", "line 1 is not 64 hexadecimal digits \\(62 characters"),
    ("# c\n" + "zz" * 32 + "\n", "line 2 is not 64 hexadecimal digits \\(64 characters, 64 of them"),
    ("ab" * 32 + "\n" + "cd" * 32 + "\n", "2 non-comment lines"),
])
def test_malformed_key_files_are_refused_without_their_content(tmp_path, text, match):
    path = tmp_path / "k"
    fd = os.open(path, os.O_WRONLY | os.O_CREAT, 0o600)
    os.write(fd, text.encode())
    os.close(fd)
    with pytest.raises(KeyFileError, match=match) as e:
        load_key(str(path))
    for line in text.splitlines():
        if len(line) > 8 and not line.startswith("#"):
            assert line not in str(e.value)


def test_missing_directory_and_binary_key_files(tmp_path):
    with pytest.raises(KeyFileError, match="cannot read key file .*No such file"):
        load_key(str(tmp_path / "none"))
    with pytest.raises(KeyFileError, match="not a regular file"):
        load_key(str(tmp_path))
    path = tmp_path / "bin"
    fd = os.open(path, os.O_WRONLY | os.O_CREAT, 0o600)
    os.write(fd, KEY)
    os.close(fd)
    with pytest.raises(KeyFileError, match="not text|not 64 hexadecimal"):
        load_key(str(path))
    with pytest.raises(KeyFileError, match="not a regular file"):
        write_key_file(str(tmp_path), KEY, overwrite=True)


@settings(max_examples=200, deadline=None)
@given(st.binary(min_size=32, max_size=32).filter(any), st.sampled_from(["", "# a comment\n", "\n\n"]),
       st.booleans())
def test_key_text_roundtrip(key, prefix, upper):
    text = format_key_text(key)
    if upper:
        text = text.upper().replace("# MIFLY", "# MiFly")
    assert parse_key_text(prefix + text) == key


@settings(max_examples=300, deadline=None)
@given(st.text(max_size=200))
def test_key_parser_never_crashes_and_never_echoes(text):
    try:
        key = parse_key_text(text)
    except KeyFileError as exc:
        msg = str(exc)
        for line in text.splitlines():
            s = line.strip()
            if len(s) >= 12 and not s.startswith("#"):
                assert s not in msg
    else:
        assert len(key) == 32 and any(key)


# ---------------------------------------------------------------------------------------------- signature check
def test_signature_check_causes():
    chk = SignatureCheck(KEY)
    good = _packer(KEY)
    first = _attitude_msg(1000).pack(good)
    assert chk.check(first) is None
    assert chk.check(_attitude_msg(1010).pack(good)) is None
    assert chk.check(first) == "replayed"                                       # played back
    assert chk.check(_attitude_msg(1020).pack(_packer())) == "unsigned"
    assert chk.check(_attitude_msg(1020).pack(_packer(OTHER_KEY))) == "bad_signature"
    assert chk.check(_attitude_msg(1020).pack(_packer(KEY, link_id=7))) == "other_link_id"
    old = _packer(KEY, system=9, timestamp=signing_timestamp(time.time() - 120.0))
    assert chk.check(_attitude_msg(1020).pack(old)) == "replayed"               # a new stream 2 min old
    assert chk.counts == {"unsigned": 1, "bad_signature": 1, "replayed": 2, "other_link_id": 1}
    assert chk.accepted == 2 and chk.link_id_of((1, 1)) == 1
    assert KEY.hex() not in repr(chk) and str(list(KEY)) not in repr(chk)


def test_a_forged_future_timestamp_does_not_lock_out_the_genuine_stream():
    chk = SignatureCheck(KEY)
    good = _packer(KEY)
    assert chk.check(_attitude_msg(1000).pack(good)) is None
    forged = bytearray(_attitude_msg(1000).pack(good))
    forged[-12:-6] = (signing_timestamp() + 10 ** 9).to_bytes(6, "little")    # far future, signature now wrong
    assert chk.check(bytes(forged)) == "bad_signature"
    assert chk.check(_attitude_msg(1010).pack(good)) is None                   # the genuine stream goes on


def test_a_given_link_id_is_enforced_from_the_first_message():
    chk = SignatureCheck(KEY, link_ids={(1, 1): 3})
    assert chk.check(_attitude_msg().pack(_packer(KEY, link_id=1))) == "other_link_id"
    assert chk.check(_attitude_msg().pack(_packer(KEY, link_id=3))) is None


@settings(max_examples=200, deadline=None)
@given(st.binary(min_size=1, max_size=300))
def test_signature_check_on_arbitrary_bytes(data):
    chk = SignatureCheck(KEY)
    cause = chk.check(data)
    assert cause in ("unsigned", "bad_signature")
    assert signature_fields(data) is None or cause == "bad_signature"


@settings(max_examples=100, deadline=None)
@given(st.integers(0, 2 ** 32 - 1), st.integers(0, 255), st.integers(1, 255), st.integers(0, 255))
def test_pymavlink_signed_frames_verify(t_ms, link_id, system, flip):
    chk = SignatureCheck(KEY)
    data = bytearray(_attitude_msg(t_ms).pack(_packer(KEY, link_id=link_id, system=system)))
    assert signature_fields(bytes(data))[0] == link_id
    assert SignatureCheck(KEY).check(bytes(data)) is None
    data[flip % len(data)] ^= 0x01 << (flip % 8)
    assert chk.check(bytes(data)) in ("bad_signature", "unsigned")


# ------------------------------------------------------------------------------------- a forger on the link (UDP)
@pytest.fixture(scope="module")
def trajectory():
    return trajectory_2d(seed=3, duration_s=60.0)


def _signed_pair(trajectory, fc_key=KEY, link_key=KEY, **link_kwargs):
    fc = EmulatedFlightController(trajectory, heading_deg=HEADING, seed=1, timesync_request_hz=10.0,
                                  signing_key=fc_key, attitude_noise_rad=0.0).start()
    events, refused = [], []
    link = FlightControllerLink(fc.url_for_companion, heading_deg=HEADING, timesync_period_s=0.05,
                                on_message=events.append, on_refused=lambda e, c: refused.append((e, c)),
                                signing_key=link_key, **link_kwargs).start()
    return fc, link, events, refused


def _angle_deg(Ra, Rb):
    return math.degrees(math.acos(np.clip((np.trace(Ra.T @ Rb) - 1) / 2, -1, 1)))


def test_signed_link_with_a_forger_on_the_same_path(trajectory):
    """A forger whose datagrams come from the autopilot's own address (a spoofed source, or a shared serial line):
    unsigned, wrongly signed, replayed and other-link-id ATTITUDE_QUATERNION and TIMESYNC are each refused and
    counted; the attitude and the clock mapping stay the autopilot's."""
    fc, link, events, refused = _signed_pair(trajectory)
    try:
        assert link.wait_heartbeat(TIMEOUT) and link.wait_synced(TIMEOUT)
        assert link.wait_for(lambda s: s["attitude"] >= 40, TIMEOUT)
        st0 = link.trust_status()
        assert st0["signing"] and st0["fc"] == [1, 1] and st0["fc_link_id"] == 1 and st0["refused_total"] == 0
        genuine = next(e for e in events if e.direction == "rx" and e.msg_type == "ATTITUDE_QUATERNION")
        t_fc_ms = int(fc.fc_time_s(time.monotonic()) * 1000) + 5
        upside_down = (0.0, 1.0, 0.0, 0.0)
        pending = list(link._pending_sync)       # a forger who sniffed our TIMESYNC requests
        forged = {
            "unsigned": [_attitude_msg(t_fc_ms, upside_down).pack(_packer())],
            "bad_signature": [_attitude_msg(t_fc_ms + 1, upside_down).pack(_packer(OTHER_KEY))],
            "other_link_id": [],
            "replayed": [genuine.data],
        }
        for ts1 in pending[-3:]:
            bad_answer = mavlink2.MAVLink_timesync_message(tc1=int(1e18), ts1=ts1)
            forged["unsigned"].append(bad_answer.pack(_packer()))
            forged["bad_signature"].append(bad_answer.pack(_packer(OTHER_KEY)))
        n_att = link.stats()["attitude"]
        for data in [d for v in forged.values() for d in v]:
            fc.inject_bytes(data)
        want = {k: len(v) for k, v in forged.items() if v}
        assert link.wait_for(lambda s: all(s["refused"][k] >= n for k, n in want.items())
                             and s["attitude"] >= n_att + 20, TIMEOUT), link.trust_status()
        status = link.trust_status()
        assert {k: status["refused"][k] for k in want} == want
        assert status["refused"]["other_address"] == 0
        assert "unsigned ×" in status["refused_text"] and "bad signature ×" in status["refused_text"]
        assert {c for _, c in refused} == set(want)
        # nothing forged reached the pipeline's hook, the attitude, or the clock
        assert not any(e.direction == "rx" and e.fields.get("q2") == 1.0 for e in events)
        for k in range(15):
            t = time.monotonic() - 0.02 - 0.01 * k
            res = link.attitude_at(t)
            assert res.ok, res.reason
            assert _angle_deg(res.R_df_a, trajectory.pose(t - fc.flight_t0_host_s)[1]) < 0.5
        now = time.monotonic()
        assert abs(link.fc_time_usec(now) * 1e-6 - fc.fc_time_s(now)) < 0.005
        # a pose still goes out signed, and the FC (pymavlink's own check) accepts it
        r = link.send_odometry(now - 0.01, [0.0, -2.0, 0.3], np.eye(3), reset_counter=0)
        assert r.sent and signature_fields(r.data)[0] == 0
        assert fc.wait_received(1, TIMEOUT) and fc.stats()["rx_refused_signature"] == 0
    finally:
        link.stop()
        fc.stop()


def test_other_link_id_is_refused_on_the_link(trajectory):
    fc, link, events, refused = _signed_pair(trajectory)
    try:
        assert link.wait_heartbeat(TIMEOUT) and link.wait_for(lambda s: s["attitude"] >= 10, TIMEOUT)
        t_ms = int(fc.fc_time_s(time.monotonic()) * 1000) + 3
        fc.inject_bytes(_attitude_msg(t_ms, (0.0, 0.0, 1.0, 0.0)).pack(_packer(KEY, link_id=9)))
        assert link.wait_for(lambda s: s["refused"]["other_link_id"] == 1, TIMEOUT)
        assert not any(e.direction == "rx" and e.fields.get("q3") == 1.0 for e in events)
    finally:
        link.stop()
        fc.stop()


def test_unsigned_autopilot_is_never_trusted_with_a_key(trajectory):
    fc = EmulatedFlightController(trajectory, heading_deg=HEADING, seed=1).start()        # no key on the FC
    link = FlightControllerLink(fc.url_for_companion, heading_deg=HEADING, signing_key=KEY).start()
    try:
        assert fc.wait_for(lambda s: s["companion_heartbeats"] >= 1, TIMEOUT)   # it hears our signed heartbeat
        assert link.wait_for(lambda s: s["refused"]["unsigned"] >= 3, TIMEOUT)
        assert not link.wait_heartbeat(0.01) and link.state.fc is None
        assert link.attitude_at(time.monotonic()).reason == "link lost"
    finally:
        link.stop()
        fc.stop()


def test_wrong_key_on_the_autopilot_means_no_link(trajectory):
    fc = EmulatedFlightController(trajectory, heading_deg=HEADING, seed=1, signing_key=OTHER_KEY).start()
    link = FlightControllerLink(fc.url_for_companion, heading_deg=HEADING, signing_key=KEY,
                                heartbeat_period_s=0.1).start()
    try:
        assert fc.wait_for(lambda s: s["rx_refused_signature"] >= 2, TIMEOUT)   # the FC refuses us
        assert fc.stats()["companion_heartbeats"] == 0 and link.state.fc is None
    finally:
        link.stop()
        fc.stop()


def test_a_forger_during_a_signed_rehearsal_changes_no_pose():
    """The whole field chain (radar emulators, pipeline, signed link, signed emulated FC) while a forger writes
    through the FC's own socket every 10 ms: unsigned and wrongly signed upside-down attitude, forged TIMESYNC
    answers, and replays of the FC's own signed messages. The poses the FC receives stay as accurate as in any
    rehearsal; every forgery is counted by its cause."""
    import threading

    from mifly.cli.run import cli_board_access
    from mifly.field.rehearsal import rehearse

    stop = threading.Event()
    threads = []

    def forger(fc):
        captured = []
        send = fc._send

        def capture(msg):            # what the genuine FC sends, signed, to play back later
            send(msg)
            if msg.get_type() in ("ATTITUDE_QUATERNION", "TIMESYNC", "HEARTBEAT") and len(captured) < 500:
                captured.append(bytes(msg.get_msgbuf()))
        fc._send = capture

        def loop():
            k = 0
            while not stop.wait(0.01):
                t_ms = int(fc.fc_time_s(time.monotonic()) * 1000) + 2
                flip = _attitude_msg(t_ms, (0.0, 0.0, 0.0, 1.0))
                fc.inject_bytes(flip.pack(_packer()))
                fc.inject_bytes(_attitude_msg(t_ms + 1, (0.0, 1.0, 0.0, 0.0)).pack(_packer(OTHER_KEY)))
                fc.inject_bytes(mavlink2.MAVLink_timesync_message(tc1=int(1e18), ts1=k).pack(_packer()))
                if len(captured) > 20:
                    fc.inject_bytes(captured[k % 20])
                k += 1
        t = threading.Thread(target=loop, daemon=True)
        t.start()
        threads.append(t)

    try:
        r = rehearse(3.0, seed=2, frame_interval_s=0.06, board_access=cli_board_access(), signing_key=KEY,
                     on_fc_started=forger)
    finally:
        stop.set()
        for t in threads:
            t.join(2.0)
    refused = r.mavlink["refused"]
    assert refused["unsigned"] > 20 and refused["bad_signature"] > 20 and refused["replayed"] > 10, refused
    assert r.mavlink["fc"] == [1, 1] and r.mavlink["signing"]
    e = r.errors_3d_m()
    assert e.size > 10 and float(np.percentile(e, 90)) < 0.15, np.percentile(e, [50, 90])
    assert max(p.attitude_error_rad for p in r.received) < math.radians(3.0)
