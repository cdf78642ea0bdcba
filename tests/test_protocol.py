"""Codec tests: framing bytes from the fact sheet, stream decoder robustness, 12-bit packing, every message."""
import struct

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from radar_hal import errors as E
from radar_hal.protocol import (AdcCalibration, AdcConfig, AlgoCalibration, BandwidthPerSecond, ChirpDuration,
                                DeviceInfo, DopplerConfig, DriverVersion, DspSettings, EndpointInfo, EndpointList,
                                FftInfo, FirmwareInfo, FlagState, FmcwConfig, FrameFormat, MinFrameInterval,
                                PayloadMessage, PgaLevel, RangeThreshold, Rbas, Rcal, Rind, Rp2g, StatusMessage,
                                StreamDecoder, Target, TargetList, Temperature, TxPower, decode_frame_iq, decode_frame_message,
                                decode_message, encode_frame_message, encode_payload_message, encode_status_message,
                                pack_12bit, unpack_12bit)
from radar_hal.protocol.packing import pack_bits, unpack_bits

H = bytes.fromhex

FAST = settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])


# --- framing: exact wire bytes of the fact sheet ----------------------------------------------------------
def test_request_bytes_match_fact_sheet():
    assert encode_payload_message(0, b"\x00") == H("5A 00 01 00 00 DB E0")
    assert encode_payload_message(0, b"\x01") == H("5A 00 01 00 01 DB E0")
    assert encode_payload_message(0, b"\x02") == H("5A 00 01 00 02 DB E0")
    assert encode_payload_message(1, Rbas.set_automatic_trigger(0)) == H("5A 01 05 00 02 00 00 00 00 DB E0")
    assert encode_payload_message(1, Rbas.get_temperature(0)) == H("5A 01 02 00 30 00 DB E0")
    assert encode_payload_message(1, Rbas.get_frame_data(False)) == H("5A 01 02 00 01 00 DB E0")
    assert encode_payload_message(1, FrameFormat(64, 16, 3, 2).encode()) == \
        H("5A 01 0B 00 41 40 00 00 00 10 00 00 00 03 02 DB E0")
    assert encode_payload_message(6, Rp2g.set_pga_level(5)) == H("5A 06 03 00 01 05 00 DB E0")
    assert encode_status_message(1, 0) == H("5B 01 00 00")


def test_endpoint_list_reply_of_fact_sheet_decodes():
    wire = H("5A 00 32 00 00 08 53 41 42 52 01 00 58 44 41 52 01 00 43 4D 46 52 01 00 4C 50 44 52 01 00"
             " 44 4E 49 52 01 00 47 32 50 52 01 00 4C 41 43 52 01 00 43 44 54 52 01 00 DB E0")
    msg = decode_message(wire)
    lst = EndpointList.decode(msg.payload)
    assert [e.tag for e in lst.endpoints] == ["RBAS", "RADX", "RFMC", "RDPL", "RIND", "RP2G", "RCAL", "RTDC"]
    assert lst.numbers()["RTDC"] == 8 and all(e.version == 1 for e in lst.endpoints)
    assert encode_payload_message(0, lst.encode()) == wire


def test_firmware_info_reply_of_fact_sheet():
    fw = FirmwareInfo(1, 1, 0, "Position2Go BGT24MTR12 Demo Radar Board")
    wire = encode_payload_message(0, fw.encode())
    assert wire[:11] == H("5A 00 2F 00 01 01 00 01 00 00 00") and wire[-3:] == H("00 DB E0")
    assert FirmwareInfo.decode(decode_message(wire).payload) == fw and fw.version == "1.1.0"


def test_encoders_reject_out_of_range():
    with pytest.raises(ValueError, match="payload length"):
        encode_payload_message(1, b"")
    with pytest.raises(ValueError, match="payload length"):
        encode_payload_message(1, b"x" * 65536)
    with pytest.raises(ValueError, match="endpoint"):
        encode_payload_message(256, b"x")
    with pytest.raises(ValueError, match="frame_interval_us"):
        Rbas.set_automatic_trigger(-1)
    with pytest.raises(ValueError, match="level"):
        Rp2g.set_pga_level(70000)


# --- stream decoder --------------------------------------------------------------------------------------------
def _all(dec: StreamDecoder, final_flush=True):
    out = []
    for _ in range(100000):
        try:
            m = dec.pop()
        except E.ProtocolError as exc:
            out.append(exc)
            continue
        if m is not None:
            out.append(m)
            continue
        if not final_flush or not dec.buffered:
            return out
        try:
            dec.flush()
        except E.Truncated as exc:
            out.append(exc)
            continue
        return out
    raise AssertionError("decoder did not terminate")


def test_decoder_splits_arbitrary_chunks():
    msgs = [PayloadMessage(1, b"\x41" + bytes(10)), StatusMessage(1, 0), PayloadMessage(8, b"\x02\x00"),
            StatusMessage(0, 0xFFFF)]
    wire = b"".join(m.encode() for m in msgs)
    dec = StreamDecoder()
    got = []
    for b in wire:
        dec.feed(bytes([b]))
        got += _all(dec, final_flush=False)
    assert got == msgs


def test_decoder_errors_are_the_documented_ones():
    dec = StreamDecoder(max_payload=100, max_endpoint=8)
    dec.feed(H("01 02 03") + H("5A 01 00 00") + H("5A 09 01 00") + H("5A 01 F0 00") + H("5A 01 01 00 22 DB E1")
             + StatusMessage(1, 0).encode())
    kinds = [type(x) for x in _all(dec)]
    assert kinds[0] is E.BadStart
    assert E.BadLength in kinds and E.BadEndpoint in kinds and E.BadEnd in kinds
    assert kinds[-1] is StatusMessage


def test_truncated_message_then_valid_message_recovers():
    good = PayloadMessage(1, b"\x35\xE0\x93\x04\x00").encode() + StatusMessage(1, 0).encode()
    dec = StreamDecoder()
    dec.feed(H("5A 01 10 00 AB CD") + good)
    out = _all(dec)
    assert PayloadMessage(1, b"\x35\xE0\x93\x04\x00") in out and out[-1] == StatusMessage(1, 0)
    assert any(isinstance(x, (E.BadEnd, E.Truncated)) for x in out)


def test_flush_reports_truncation_with_partial_bytes():
    dec = StreamDecoder()
    dec.feed(H("5A 01 10 00 AB"))
    assert dec.pop() is None
    with pytest.raises(E.Truncated) as info:
        dec.flush()
    assert info.value.partial == H("5A 01 10 00 AB") and info.value.expected == 22


messages = st.one_of(
    st.builds(PayloadMessage, st.integers(0, 8), st.binary(min_size=1, max_size=40)),
    st.builds(StatusMessage, st.integers(0, 8), st.integers(0, 0xFFFF)))


@FAST
@given(st.binary(max_size=400), st.integers(1, 64))
def test_random_bytes_raise_only_protocol_errors_and_terminate(data, chunk):
    dec = StreamDecoder(max_payload=300, max_endpoint=8)
    for i in range(0, len(data), chunk):
        dec.feed(data[i:i + chunk])
        for x in _all(dec, final_flush=False):
            assert isinstance(x, (PayloadMessage, StatusMessage, E.ProtocolError))
    for x in _all(dec):
        assert isinstance(x, (PayloadMessage, StatusMessage, E.ProtocolError))
    assert dec.buffered == 0


@FAST
@given(st.binary(max_size=200).map(lambda b: b.replace(b"\x5b", b"\x00")), messages, messages)
def test_valid_message_after_garbage_is_recovered(garbage, m1, m2):
    # A 0x5B in the garbage could form a fake 4-byte status that swallows the next start byte: that is
    # inherent to the protocol (no CRC), so the property is stated for garbage without status start bytes.
    dec = StreamDecoder(max_payload=300)
    dec.feed(garbage + m1.encode() + m2.encode())
    out = _all(dec)
    assert out[-1] == m2
    assert m1 in out


@FAST
@given(messages, st.data())
def test_truncated_and_corrupted_messages(msg, data):
    wire = bytearray(msg.encode())
    cut = data.draw(st.integers(0, len(wire) - 1))
    flip = data.draw(st.integers(0, len(wire) - 1))
    corrupted = bytearray(wire)
    corrupted[flip] ^= data.draw(st.integers(1, 255))
    follow = StatusMessage(2, 7).encode()
    for broken in (bytes(wire[:cut]), bytes(corrupted)):
        dec = StreamDecoder(max_payload=300)
        dec.feed(broken + follow)
        out = _all(dec)
        assert all(isinstance(x, (PayloadMessage, StatusMessage, E.ProtocolError)) for x in out)
    # the cut message itself is never delivered (bytes inside its payload may still form other messages)
    dec = StreamDecoder(max_payload=300)
    dec.feed(bytes(wire[:cut]))
    assert msg not in _all(dec)


# --- packing ---------------------------------------------------------------------------------------------------
def test_12bit_packing_matches_documented_formula():
    s0, s1 = 0xABC, 0x123
    b = pack_12bit(np.array([s0, s1]))
    assert b == bytes([s0 & 0xFF, (s0 >> 8) | ((s1 & 0x0F) << 4), s1 >> 4])
    assert unpack_12bit(b, 2).tolist() == [s0, s1]
    assert pack_12bit(np.array([0xFFF])) == H("FF 0F")


@FAST
@given(st.lists(st.integers(0, 4095), max_size=300))
def test_12bit_roundtrip(values):
    codes = np.array(values, dtype=np.uint16)
    packed = pack_12bit(codes)
    assert len(packed) == (len(values) * 12 + 7) // 8
    assert np.array_equal(unpack_12bit(packed, len(values)), codes)


@FAST
@given(st.integers(1, 16), st.lists(st.integers(0, 65535), max_size=50))
def test_generic_bit_width_roundtrip(bits, values):
    codes = np.array([v % (1 << bits) for v in values], dtype=np.uint16)
    assert np.array_equal(unpack_bits(pack_bits(codes, bits), len(codes), bits), codes)


def test_pack_rejects_out_of_range_codes():
    with pytest.raises(ValueError, match="0…4095"):
        pack_12bit(np.array([4096]))
    with pytest.raises(ValueError, match="0…4095"):
        pack_12bit(np.array([-1]))
    with pytest.raises(ValueError, match="bytes"):
        unpack_12bit(b"\x00\x00", 2)


# --- frame message --------------------------------------------------------------------------------------------
def test_frame_message_layout_and_size():
    rng = np.random.default_rng(3)
    codes = rng.integers(0, 4096, (16, 2, 2, 64), dtype=np.uint16)
    payload = encode_frame_message(0x1234, codes)
    assert len(payload) == 6162  # the fact sheet's L for the default frame
    assert payload[:18] == struct.pack("<BIIBIBBBB", 0, 0x1234, 16, 2, 64, 3, 1, 12, 0)
    hdr, back = decode_frame_message(payload)
    assert hdr.frame_number == 0x1234 and back.shape == (16, 2, 2, 64) and back.dtype == np.uint16
    assert np.array_equal(back, codes)
    # wire order: chirp 0 = I_rx1[N], Q_rx1[N], I_rx2[N], Q_rx2[N]
    assert np.array_equal(unpack_12bit(payload[18:], 4 * 64), codes[0].reshape(-1))


def test_frame_message_single_antenna_and_interleaved_formats():
    codes = np.arange(2 * 1 * 2 * 32, dtype=np.uint16).reshape(2, 1, 2, 32)
    hdr, back = decode_frame_message(encode_frame_message(7, codes, rx_mask=2))
    assert hdr.num_rx == 1 and hdr.rx_mask == 2 and np.array_equal(back, codes)
    hdr, back = decode_frame_message(encode_frame_message(7, codes, data_format=2))
    assert np.array_equal(back, codes)
    real = codes[:, :, :1]
    hdr, back = decode_frame_message(encode_frame_message(7, real, data_format=0))
    assert back.shape == (2, 1, 1, 32) and np.array_equal(back, real)


def test_frame_message_length_mismatch_is_rejected():  # fact sheet §12.7: the host lib drops such frames
    payload = encode_frame_message(1, np.zeros((1, 2, 2, 32), np.uint16))
    for bad in (payload[:-1], payload + b"\x00", b"\x00" * 10, b"\x01" + payload[1:]):
        with pytest.raises(E.MalformedReply):
            decode_frame_message(bad)
    hdr = bytearray(payload)
    hdr[17] = 1
    with pytest.raises(E.UnsupportedFrameLayout):
        decode_frame_message(bytes(hdr))


@FAST
@given(st.binary(max_size=120))
def test_frame_decoder_on_random_payloads_raises_only_malformed(data):
    try:
        decode_frame_message(data)
    except E.MalformedReply:
        pass


# --- every message ----------------------------------------------------------------------------------------------
ROUNDTRIP = [
    (FirmwareInfo(1, 0, 3, "x"), FirmwareInfo.decode),
    (DriverVersion(1, 1, 0), DriverVersion.decode),
    (DeviceInfo(24025000, 24225000, 1, 2, 7, 1, 1, 2, 0, 1, "Position2Go BGT24MTR12 Demo Radar Board"),
     DeviceInfo.decode),
    (Temperature(0, -1250), Temperature.decode),
    (TxPower(0, 4500), TxPower.decode),
    (ChirpDuration(300000), ChirpDuration.decode),
    (MinFrameInterval(11000), MinFrameInterval.decode),
    (FrameFormat(128, 32, 1, 2), FrameFormat.decode),
    (FftInfo(256, 0, 1, 0.5), FftInfo.decode),
    (FmcwConfig(24025000, 24225000, 0, 7), FmcwConfig.decode),
    (BandwidthPerSecond(666666), BandwidthPerSecond.decode),
    (AdcConfig(213333, 12, 0), AdcConfig.decode),
    (PgaLevel(4), PgaLevel.decode),
    (DopplerConfig(24120000, 7), DopplerConfig.decode),
    (FlagState(2, 1), lambda p: FlagState.decode(p, 2)),
    (FlagState(5, 0), lambda p: FlagState.decode(p, 5)),
    (AlgoCalibration(8, 12, -30), lambda p: AlgoCalibration.decode(p, 8)),
    (DspSettings(), DspSettings.decode),
    (TargetList((Target(1, 3.0, 150.0, -10.0, 0.0, 1.5, 0.0, 0.0),)), TargetList.decode),
    (RangeThreshold(100), RangeThreshold.decode),
    (EndpointList((EndpointInfo(0x52424153, 1),)), EndpointList.decode),
]


@pytest.mark.parametrize("msg,decode", ROUNDTRIP, ids=[type(m).__name__ for m, _ in ROUNDTRIP])
def test_message_roundtrip_and_exact_length(msg, decode):
    payload = msg.encode()
    assert decode(payload) == msg
    with pytest.raises(E.MalformedReply):
        decode(bytes([payload[0] ^ 0x80]) + payload[1:])
    if not isinstance(msg, (FirmwareInfo, DeviceInfo)):  # these end in a string: any length ≥ minimum
        with pytest.raises(E.MalformedReply):
            decode(payload + b"\x00")
    with pytest.raises(E.MalformedReply):
        decode(payload[:1])


def test_documented_reply_codes():  # fact sheet §12.2: some replies reuse the request code
    assert BandwidthPerSecond.CODE == 0x02 and PgaLevel.CODE == 0x01 and TargetList.CODE == 0x02
    assert DspSettings().encode()[0] == 0x00 and len(DspSettings().encode()) == 27


def test_adc_calibration_and_rcal_rind_commands():
    cal = AdcCalibration(2, np.array([1, 2, 4095], np.uint16))
    payload = cal.encode()
    assert payload[:3] == H("02 06 00")
    assert AdcCalibration.decode(payload, 2).samples.tolist() == [1, 2, 4095]
    with pytest.raises(E.MalformedReply):
        AdcCalibration.decode(payload[:-1], 2)
    assert Rcal.command(Rcal.READ_ADC_SRAM) == b"\x05" and Rcal.store_algo(10, -5) == H("07 0A 00 FB FF")
    assert Rind.set_duty_cycle(False) == b"\x00" and Rind.query_lna() == b"\x05"
    with pytest.raises(ValueError, match="code"):
        Rcal.command(0x07)


# --- status codes → exceptions -----------------------------------------------------------------------------------
@pytest.mark.parametrize("ep,code,cls", [
    (1, 0x0002, E.BusyError), (1, 0x0004, E.FrameTimeoutError), (1, 0x0005, E.UnsupportedFrameIntervalError),
    (1, 0x0008, E.UnsupportedFrameFormatError), (3, 0x0009, E.FrequencyOutOfRangeError),
    (3, 0x000A, E.TxPowerOutOfRangeError), (1, 0x000B, E.UnavailableSignalPartError),
    (8, 0x000C, E.ParameterOutOfRangeError), (3, 0x0020, E.UnsupportedFmcwDirectionError),
    (2, 0x0050, E.SampleRateOutOfRangeError), (2, 0x0051, E.UnsupportedAdcResolutionError),
    (6, 0x0052, E.UnsupportedPgaGainError), (1, 0x8000, E.FeatureUnavailableError),
    (1, 0xFFFF, E.InvalidPayloadError), (0, 0x0001, E.MessageTimeoutError), (0, 0x0002, E.BadStartStatus),
    (0, 0x0003, E.BadEndpointStatus), (0, 0x0005, E.NoPayloadStatus), (0, 0x0006, E.PayloadTooLargeStatus),
    (0, 0x0007, E.BadEndStatus), (0, 0xFFFF, E.InvalidProtocolCommand), (1, 0x0123, E.RadarStatusError),
])
def test_status_codes_map_to_exceptions(ep, code, cls):
    exc = E.status_error(ep, code, "do something")
    assert type(exc) is cls and exc.code == code and exc.endpoint == ep
    assert exc.meaning in str(exc) and "do something" in str(exc)
    assert isinstance(exc, E.DeviceStatusError)


def test_same_code_means_different_things_at_protocol_and_radar_level():
    assert E.status_error(0, 2).meaning == "bad start byte"
    assert E.status_error(1, 2).meaning.startswith("busy")
    with pytest.raises(ValueError):
        E.status_error(1, 0)


def test_frame_iq_cube():
    codes = np.random.default_rng(5).integers(0, 4096, (3, 2, 2, 32), dtype=np.uint16)
    hdr, cube = decode_frame_iq(encode_frame_message(9, codes))
    assert cube.shape == (2, 3, 32) and cube.dtype == np.complex128
    assert cube[1, 2, 5] == complex(codes[2, 1, 0, 5], codes[2, 1, 1, 5])
    with pytest.raises(E.MalformedReply):
        decode_frame_iq(encode_frame_message(9, codes[:, :, :1], data_format=0))
