"""Emulator tests (no I/O, fake clock): documented behaviour and every quirk of fact sheet §12 on the device side."""
import numpy as np
import pytest

from radar_hal.emulator import Position2GoEmulator
from radar_hal.protocol import (AdcConfig, AlgoCalibration, BandwidthPerSecond, ChirpDuration, DspSettings,
                                EndpointList, FmcwConfig, FrameFormat, MinFrameInterval, PayloadMessage, PgaLevel,
                                Rbas, Rcal, Rfmc, Rind, Rp2g, Rtdc, StatusMessage, StreamDecoder, Temperature,
                                decode_frame_message, encode_payload_message)

H = bytes.fromhex


class Clock:
    def __init__(self):
        self.t = 100.0

    def __call__(self):
        return self.t


def make(**kw):
    clock = Clock()
    kw.setdefault("deaf_timeout_s", 0.5)
    return Position2GoEmulator(clock=clock, **kw), clock


def send(emu, ep, payload):
    return decode(emu.process(encode_payload_message(ep, payload)))


def decode(raw):
    dec = StreamDecoder()
    dec.feed(raw)
    return dec.messages()


def stopped(**kw):
    emu, clock = make(**kw)
    assert send(emu, 1, Rbas.set_automatic_trigger(0)) == [StatusMessage(1, 0)]
    return emu, clock


def test_endpoint_layouts_of_both_generations():
    emu, _ = make()
    out = send(emu, 0, b"\x00")
    assert [e.tag for e in EndpointList.decode(out[0].payload).endpoints] == \
        ["RBAS", "RADX", "RFMC", "RDPL", "RIND", "RP2G", "RCAL", "RTDC"]
    assert out[1] == StatusMessage(0, 0)
    old, _ = make(firmware="1.0.3")
    tags = [e.tag for e in EndpointList.decode(send(old, 0, b"\x00")[0].payload).endpoints]
    assert tags == ["RBAS", "RADX", "RFMC", "RIND", "RP2G", "RCAL"] and old.generation == "older"


def test_quirk6_power_on_trigger_makes_configuration_busy():
    emu, clock = make()
    out = send(emu, 1, FrameFormat(32, 8, 3).encode())
    assert out[-1] == StatusMessage(1, 0x0002)
    assert send(emu, 3, FmcwConfig(24025000, 24125000).encode())[-1] == StatusMessage(3, 0x0002)
    assert send(emu, 2, AdcConfig(200000).encode())[-1] == StatusMessage(2, 0x0002)
    # get-frame wait=0 right after power-on: nothing ready yet (150 ms period)
    assert send(emu, 1, Rbas.get_frame_data(False)) == [StatusMessage(1, 0x0004)]
    clock.t += 0.151
    out = send(emu, 1, Rbas.get_frame_data(False))
    assert out[0].code == 0x00 and out[-1] == StatusMessage(1, 0)
    assert send(emu, 1, Rbas.set_automatic_trigger(0)) == [StatusMessage(1, 0)]
    assert send(emu, 1, FrameFormat(32, 8, 3).encode())[-1] == StatusMessage(1, 0)


def test_quirk1_and_11_notifications_before_status_even_on_failure():
    emu, _ = make()
    for fmt, code in ((FrameFormat(64, 16, 3), 0x0002), (FrameFormat(128, 8, 3), 0)):
        if code == 0:
            send(emu, 1, Rbas.set_automatic_trigger(0))
        out = send(emu, 1, fmt.encode())
        assert [(m.endpoint, m.payload[0]) for m in out[:-1]] == \
            [(1, 0x41), (1, 0x35), (1, 0x37), (2, 0x01), (3, 0x02), (8, 0x02)]
        assert out[-1] == StatusMessage(1, code)
    assert FrameFormat.decode(out[0].payload) == FrameFormat(128, 8, 3)
    assert ChirpDuration.decode(out[1].payload).chirp_duration_ns == 300_000
    assert MinFrameInterval.decode(out[2].payload).min_interval_us == 8 * 500 + 3000
    assert AdcConfig.decode(out[3].payload).sample_rate_hz == 426_666


def test_older_firmware_sends_no_adc_notification():
    emu, _ = stopped(firmware="1.0.3")
    out = send(emu, 1, FrameFormat(64, 16, 3).encode())
    assert [(m.endpoint, m.payload[0]) for m in out[:-1]] == [(1, 0x41), (1, 0x35), (1, 0x37), (3, 0x02)]


def test_quirk2_reply_codes():
    emu, _ = stopped()
    assert send(emu, 3, Rfmc.get_bandwidth_per_second())[0].payload[0] == 0x02
    assert PgaLevel.decode(send(emu, 6, Rp2g.get_pga_level())[0].payload).level == 4
    assert send(emu, 8, Rtdc.get_dsp_settings())[0].payload[0] == 0x00
    assert send(emu, 8, Rtdc.get_targets())[0].payload == b"\x02\x00"


@pytest.mark.parametrize("ep,payload", [
    (0, b"\x00"), (0, b"\x01"), (1, Rbas.get_frame_format()), (1, Rbas.get_device_info()),
    (1, Rbas.get_temperature(0)), (1, Rbas.set_automatic_trigger(0)), (1, FrameFormat(64, 16, 3).encode()),
    (2, AdcConfig(213333).encode()), (3, FmcwConfig(24025000, 24225000).encode()), (6, Rp2g.set_pga_level(3)),
    (5, Rind.query_duty_cycle()), (7, Rcal.store_algo(1, 2)), (8, Rtdc.get_targets()),
])
def test_quirk3_exact_payload_length(ep, payload):
    emu, _ = stopped()
    assert send(emu, ep, payload + b"\x00")[-1] == StatusMessage(ep, 0xFFFF)
    if len(payload) > 1:
        assert send(emu, ep, payload[:-1])[-1] == StatusMessage(ep, 0xFFFF)


def test_dsp_settings_accept_18_bytes_or_more():
    emu, _ = stopped()
    s = DspSettings(min_range_cm=50, max_range_cm=800)
    assert send(emu, 8, Rtdc.set_dsp_settings(s)[:18]) == [StatusMessage(8, 0)]
    assert DspSettings.decode(send(emu, 8, Rtdc.get_dsp_settings())[0].payload).max_range_cm == 800
    assert send(emu, 8, Rtdc.set_dsp_settings(s)[:17])[-1] == StatusMessage(8, 0xFFFF)
    assert send(emu, 8, Rtdc.set_dsp_settings(DspSettings(num_of_tracks=6))) == [StatusMessage(8, 0x000C)]


def test_quirk4_deaf_after_framing_error_until_silence():
    emu, clock = stopped()
    assert decode(emu.process(H("5A 01 01 00 40 DB E1"))) == [StatusMessage(0, 0x0007)]
    assert emu.state == "CONFUSED"
    clock.t += 0.4
    assert emu.process(encode_payload_message(0, b"\x00")) == b""  # ignored; also restarts the silence
    clock.t += 0.4
    assert emu.process(encode_payload_message(0, b"\x00")) == b""
    clock.t += 0.51
    emu.poll()
    assert emu.read_output() == b"" and emu.state == "IDLE"  # no status on leaving CONFUSED
    assert send(emu, 0, b"\x00")[-1] == StatusMessage(0, 0)


@pytest.mark.parametrize("wire,code", [
    (H("00 01 01 00 40 DB E0"), 0x0002), (H("5A 09 01 00 40 DB E0"), 0x0003), (H("5A 01 00 00"), 0x0005),
    (H("5A 01 01 02") + bytes(513) + H("DB E0"), 0x0006), (H("5A 01 01 00 40 00 00"), 0x0007)])
def test_framing_status_codes(wire, code):
    emu, _ = stopped()
    assert decode(emu.process(wire))[0] == StatusMessage(0, code)
    assert emu.state == "CONFUSED"


def test_partial_message_times_out_with_status_0x0001():
    emu, clock = stopped()
    assert emu.process(H("5A 01")) == b""
    assert emu.next_deadline() == pytest.approx(clock.t + 0.5)
    clock.t += 0.6
    assert decode(emu.process()) == [StatusMessage(0, 0x0001)]
    assert send(emu, 1, Rbas.get_frame_format())[-1] == StatusMessage(1, 0)


def test_quirk5_reset_sends_two_statuses():
    emu, _ = stopped()
    assert send(emu, 0, b"\x02") == [StatusMessage(0, 0), StatusMessage(0, 0)]
    reboot, _ = stopped(reset_hook="reboot")
    assert send(reboot, 0, b"\x02") == [StatusMessage(0, 0)]
    assert reboot.triggered  # back to the power-on state
    nohook, _ = stopped(reset_hook=None)
    assert send(nohook, 0, b"\x02") == [StatusMessage(0, 0xFFFF)]


def test_quirk8_receive_buffer_option():
    emu, _ = stopped(rx_buffer_bytes=1024)
    assert send(emu, 1, b"\x40" + bytes(600))[-1] == StatusMessage(1, 0xFFFF)


def test_quirk9_frames_are_12bit_packed_unsigned_codes():
    def source(config, n, t):
        return np.full((config.chirps_per_frame, 2, 2, config.samples_per_chirp), 4095, np.uint16)
    emu, clock = stopped(frame_source=source)
    send(emu, 1, FrameFormat(32, 2, 3).encode())
    out = send(emu, 1, Rbas.get_frame_data(True))
    assert out == [] and emu.state == "BUSY_WAIT"  # manual acquisition takes 2 × 500 µs
    clock.t += 0.0011
    out = decode(emu.process())
    hdr, codes = decode_frame_message(out[0].payload)
    assert len(out[0].payload) == 18 + 2 * 2 * 2 * 32 * 3 // 2 and codes.max() == 4095 == codes.min()
    assert hdr.adc_resolution == 12 and hdr.data_format == 1 and hdr.interleaved_rx == 0


@pytest.mark.parametrize("mask,n_rx", [(1, 1), (2, 1), (3, 2), (0, 2)])
def test_quirk10_rx_mask_selection(mask, n_rx):
    def source(config, n, t):
        c = np.zeros((config.chirps_per_frame, 2, 2, config.samples_per_chirp), np.uint16)
        c[:, 1] = 7  # antenna 2 marked
        return c
    emu, clock = stopped(frame_source=source)
    assert send(emu, 1, FrameFormat(32, 1, mask).encode())[-1] == StatusMessage(1, 0)
    send(emu, 1, Rbas.get_frame_data(True))
    clock.t += 0.01
    hdr, codes = decode_frame_message(decode(emu.process())[0].payload)
    assert hdr.num_rx == n_rx and hdr.rx_mask == mask
    if mask == 2:
        assert codes.min() == 7


def test_rx_mask_zero_reject_option():
    emu, _ = stopped(rx_mask_zero="reject")
    assert send(emu, 1, FrameFormat(32, 1, 0).encode())[-1] == StatusMessage(1, 0x0006)


def test_older_firmware_always_sends_both_antennas_and_temperature_every_frame():
    emu, clock = stopped(firmware="1.0.3")
    send(emu, 1, FrameFormat(32, 1, 1).encode())
    for _ in range(3):
        send(emu, 1, Rbas.get_frame_data(True))
        clock.t += 0.01
        out = decode(emu.process())
        assert decode_frame_message(out[0].payload)[0].num_rx == 2
        assert out[1].payload[0] == 0x31 and out[2] == StatusMessage(1, 0)


def test_set_frame_format_validation_order():
    emu, _ = stopped()
    cases = [(FrameFormat(64, 16, 3, 1), 0x000B), (FrameFormat(64, 16, 4), 0x0006), (FrameFormat(64, 0, 3), 0x0008),
             (FrameFormat(64, 65, 3), 0x0008), (FrameFormat(512, 16, 3), 0x0008), (FrameFormat(100, 16, 3), 0x0050),
             (FrameFormat(256, 32, 3), 0x0008), (FrameFormat(256, 16, 3), 0), (FrameFormat(64, 64, 3), 0)]
    for fmt, code in cases:
        assert send(emu, 1, fmt.encode())[-1] == StatusMessage(1, code), fmt


def test_fmcw_adc_pga_validation():
    emu, _ = stopped()
    for cfg, code in ((FmcwConfig(24_000_000, 24_225_000), 0x0009), (FmcwConfig(24_125_000, 24_100_000), 0x0009),
                      (FmcwConfig(24_100_000, 24_100_500), 0x0009), (FmcwConfig(24_025_000, 24_225_000, 0, 8), 0x000A),
                      (FmcwConfig(24_025_000, 24_225_000, 2, 7), 0x0020)):
        assert send(emu, 3, cfg.encode())[-1] == StatusMessage(3, code)
    out = send(emu, 3, FmcwConfig(24_050_000, 24_150_000, 0, 5).encode())
    assert [(m.endpoint, m.payload[0]) for m in out[:-1]] == [(1, 0x33), (3, 0x01), (3, 0x02)]
    assert out[-1] == StatusMessage(3, 0)
    for cfg, code in ((AdcConfig(0), 0x0050), (AdcConfig(1_600_000), 0x0050), (AdcConfig(200_000, 10), 0x0051),
                      (AdcConfig(20_000), 0x0050)):  # 64 / 20 kHz = 3.2 ms > 3000 µs
        assert send(emu, 2, cfg.encode())[-1] == StatusMessage(2, code)
    out = send(emu, 2, AdcConfig(320_000).encode())
    assert [(m.endpoint, m.payload[0]) for m in out[:-1]] == [(1, 0x35), (1, 0x37), (3, 0x02), (2, 0x01)]
    assert ChirpDuration.decode(out[0].payload).chirp_duration_ns == 200_000
    assert BandwidthPerSecond.decode(out[2].payload).mhz_per_s == 500_000
    assert send(emu, 6, Rp2g.set_pga_level(8)) == [StatusMessage(6, 0x0052)]
    assert send(emu, 6, Rp2g.set_pga_level(7)) == [StatusMessage(6, 0)]


def test_rbas_status_codes():
    emu, _ = stopped()
    assert send(emu, 1, Rbas.get_temperature(1)) == [StatusMessage(1, 0x0007)]
    assert send(emu, 1, Rbas.get_tx_power(1)) == [StatusMessage(1, 0x0006)]
    assert send(emu, 1, Rbas.enable_test_mode(1, 3, 24_125_000, 7)) == [StatusMessage(1, 0x8000)]
    assert send(emu, 1, Rbas.set_automatic_trigger(10_999)) == [StatusMessage(1, 0x0005)]
    assert send(emu, 1, b"\x77") == [StatusMessage(1, 0xFFFF)]
    assert send(emu, 0, b"\x05") == [StatusMessage(0, 0xFFFF)]
    assert send(emu, 1, Rbas.get_fft_info())[0].payload[0] == 0x43
    old, _ = stopped(firmware="1.0.3")
    assert send(old, 1, Rbas.get_fft_info()) == [StatusMessage(1, 0xFFFF)]


def test_min_frame_interval_options():
    emu, _ = stopped()
    assert MinFrameInterval.decode(send(emu, 1, Rbas.get_min_frame_interval())[0].payload).min_interval_us == 11_000
    send(emu, 5, Rind.set_duty_cycle(False))
    assert MinFrameInterval.decode(send(emu, 1, Rbas.get_min_frame_interval())[0].payload).min_interval_us == 9_000
    algo, _ = stopped(algorithm_time_us=12_000)
    assert MinFrameInterval.decode(send(algo, 1, Rbas.get_min_frame_interval())[0].payload).min_interval_us == 23_000


def test_frame_timing_newest_frame_and_overwrite():
    emu, clock = stopped()
    send(emu, 1, FrameFormat(32, 1, 3).encode())
    assert send(emu, 1, Rbas.set_automatic_trigger(10_000)) == [StatusMessage(1, 0)]
    t0 = clock.t
    assert send(emu, 1, Rbas.get_frame_data(False)) == [StatusMessage(1, 0x0004)]
    assert send(emu, 1, Rbas.get_frame_data(True)) == []  # blocks until frame 0 at t0 + 10 ms
    assert emu.next_deadline() == pytest.approx(t0 + 0.010)
    clock.t = t0 + 0.010
    out = decode(emu.process())
    assert decode_frame_message(out[0].payload)[0].frame_number == 0
    clock.t = t0 + 0.0455  # frames 1, 2, 3 ready: only the newest is sent
    out = send(emu, 1, Rbas.get_frame_data(False))
    assert decode_frame_message(out[0].payload)[0].frame_number == 3
    # host bytes during a blocking wait are queued and answered after the frame
    assert decode(emu.process(encode_payload_message(1, Rbas.get_frame_data(True))
                              + encode_payload_message(1, Rbas.get_frame_format()))) == []
    clock.t = t0 + 0.050
    out = decode(emu.process())
    assert decode_frame_message(out[0].payload)[0].frame_number == 4
    assert [m for m in out if isinstance(m, StatusMessage)] == [StatusMessage(1, 0), StatusMessage(1, 0)]
    assert isinstance(out[-2], PayloadMessage) and out[-2].payload[0] == 0x41
    # restarting the trigger resets the frame counter
    send(emu, 1, Rbas.set_automatic_trigger(10_000))
    clock.t += 0.0101
    assert decode_frame_message(send(emu, 1, Rbas.get_frame_data(True))[0].payload)[0].frame_number == 0


def test_frame_numbers_wrap_at_16_bits():
    emu, clock = stopped()
    send(emu, 1, FrameFormat(32, 1, 3).encode())
    send(emu, 1, Rbas.set_automatic_trigger(5000))
    clock.t += 0.005 * 65537 + 0.001
    assert decode_frame_message(send(emu, 1, Rbas.get_frame_data(False))[0].payload)[0].frame_number == 0


def test_temperature_message_only_on_change_in_newer_firmware():
    emu, clock = stopped(seed=4)
    send(emu, 1, FrameFormat(32, 1, 3).encode())
    send(emu, 1, Rbas.set_automatic_trigger(5000))
    temps = 0
    for _ in range(60):
        clock.t += 0.005
        out = send(emu, 1, Rbas.get_frame_data(False))
        temps += sum(1 for m in out if isinstance(m, PayloadMessage) and m.payload[0] == 0x31)
    assert 1 <= temps < 30
    t = Temperature.decode(send(emu, 1, Rbas.get_temperature(0))[0].payload)
    assert 20 < t.temp_c < 45


def test_frame_source_receives_config_and_shape_is_checked():
    seen = []

    def source(config, n, t):
        seen.append((config.samples_per_chirp, config.chirps_per_frame, config.num_rx, n, t))
        return np.zeros((config.chirps_per_frame, 2, 2, config.samples_per_chirp), np.uint16)
    emu, clock = stopped(frame_source=source)
    send(emu, 1, FrameFormat(128, 4, 3).encode())
    send(emu, 1, Rbas.set_automatic_trigger(20_000))
    clock.t += 0.021
    send(emu, 1, Rbas.get_frame_data(False))
    assert seen[0][:4] == (128, 4, 2, 0) and seen[0][4] == pytest.approx(clock.t - 0.001)

    bad, clock = stopped(frame_source=lambda c, n, t: np.zeros((1, 1, 2, 3), np.uint16))
    send(bad, 1, Rbas.get_frame_data(True))
    clock.t += 0.1
    with pytest.raises(ValueError, match="frame_source"):
        bad.poll()


def test_calibration_endpoint_store_read_clear():
    emu, _ = stopped()
    assert send(emu, 7, Rcal.store_algo(12, -7)) == [StatusMessage(7, 0)]
    assert AlgoCalibration.decode(send(emu, 7, Rcal.command(0x08))[0].payload, 8) == AlgoCalibration(8, 12, -7)
    assert send(emu, 7, Rcal.store_algo(12, -31)) == [StatusMessage(7, 0x000C)]
    send(emu, 7, Rcal.command(0x09))
    assert AlgoCalibration.decode(send(emu, 7, Rcal.command(0x08))[0].payload, 8).distance_offset_cm == 0
    assert send(emu, 7, Rcal.command(0x02))[0].payload == H("02 00 00")


def test_power_cycle_returns_to_boot_state():
    emu, clock = stopped()
    send(emu, 6, Rp2g.set_pga_level(1))
    emu.power_cycle()
    assert emu.triggered and emu.power_cycles == 1
    assert PgaLevel.decode(send(emu, 6, Rp2g.get_pga_level())[0].payload).level == 4
    assert AdcConfig.decode(send(emu, 2, b"\x00")[0].payload).sample_rate_hz == 213_675


def test_constructor_validates_options():
    for kw, word in (({"firmware": "1.1"}, "firmware"), ({"endpoints": 7}, "endpoints"),
                     ({"temperature_mode": "x"}, "temperature_mode"), ({"rx_mask_zero": "x"}, "rx_mask_zero"),
                     ({"reset_hook": "x"}, "reset_hook"), ({"deaf_timeout_s": 0}, "deaf_timeout_s")):
        with pytest.raises(ValueError, match=word):
            Position2GoEmulator(**kw)


def frame_numbers(out):
    return [decode_frame_message(m.payload)[0].frame_number for m in out
            if isinstance(m, PayloadMessage) and m.payload[0] == 0x00 and len(m.payload) > 18]


def triggered_10ms(**kw):
    emu, clock = stopped(**kw)
    send(emu, 1, FrameFormat(32, 1, 3).encode())
    assert send(emu, 1, Rbas.set_automatic_trigger(10_000)) == [StatusMessage(1, 0)]
    return emu, clock, clock.t


def test_pending_request_gets_the_next_frame_even_when_the_emulator_wakes_late():
    emu, clock, t0 = triggered_10ms()
    assert frame_numbers(send(emu, 1, Rbas.get_frame_data(True))) == []  # pending: frame 0 at t0 + 10 ms
    clock.t = t0 + 0.0455  # the emulator's thread wakes 35 ms late: frames 1…3 are ready by its clock
    assert frame_numbers(decode(emu.process())) == [0]  # the board sent frame 0 at its ready time
    # the host answered at once on the board's time line (10 ms + its 0.5 ms): frame 1 is still the one due
    assert frame_numbers(send(emu, 1, Rbas.get_frame_data(True))) == [1]
    assert frame_numbers(send(emu, 1, Rbas.get_frame_data(True))) == [2]
    assert emu.frames_overwritten == 0
    # a host really late on the board's time line still loses what the board overwrote
    clock.t += 0.040
    assert frame_numbers(send(emu, 1, Rbas.get_frame_data(True))) == [6]
    assert emu.frames_overwritten == 3 and emu.host_late_max_s > 0.02
    assert [(o.first, o.count) for o in emu.overwrites] == [(3, 3)]
    assert emu.overwrites[0].request_s == clock.t and emu.overwrites[0].previous_sent_s == pytest.approx(clock.t - 0.04)


def test_queued_requests_are_answered_in_order_one_frame_each():
    emu, clock, t0 = triggered_10ms()
    request = encode_payload_message(1, Rbas.get_frame_data(True))
    assert decode(emu.process(request * 3)) == []
    clock.t = t0 + 0.0301  # the frames 0, 1, 2 have been ready: one reply per queued request
    out = decode(emu.process())
    assert frame_numbers(out) == [0, 1, 2]
    assert [m for m in out if isinstance(m, StatusMessage)] == [StatusMessage(1, 0)] * 3


def test_prepared_frames_are_the_frames_sent_without_preparation():
    def run(prepare):
        emu, clock, t0 = triggered_10ms(frame_source=lambda c, n, t: np.full(
            (c.chirps_per_frame, 2, 2, c.samples_per_chirp), (n * 7 + int(t * 1e4)) % 4096, np.uint16))
        payloads, calls = [], []
        source = emu.frame_source
        emu.frame_source = lambda c, n, t: calls.append((n, t)) or source(c, n, t)
        for k in range(4):
            if prepare:
                assert emu.prepare_next_frame() and not emu.prepare_next_frame()  # once per frame
            clock.t = t0 + 0.010 * (k + 1)
            out = send(emu, 1, Rbas.get_frame_data(True))
            payloads.append(next(m.payload for m in out if m.payload[0] == 0x00 and len(m.payload) > 18))
        if prepare:  # a configuration change discards the prepared frame
            emu.prepare_next_frame()
            send(emu, 1, Rbas.set_automatic_trigger(0))
            send(emu, 1, FrameFormat(64, 2, 3).encode())
            send(emu, 1, Rbas.set_automatic_trigger(10_000))
            clock.t += 0.0101
            hdr, codes = decode_frame_message(next(m.payload for m in send(emu, 1, Rbas.get_frame_data(True))
                                                   if m.payload[0] == 0x00 and len(m.payload) > 18))
            assert codes.shape == (2, 2, 2, 64) and hdr.frame_number == 0
        return payloads, calls[:4]

    plain, plain_calls = run(False)
    prepared, prepared_calls = run(True)
    assert prepared == plain and prepared_calls == plain_calls


def test_frames_prepared_several_ahead_are_the_frames_sent_without_preparation():
    """prepare_depth 3: up to three frames made ahead, one per call, in frame order; the host gets the same
    frames, the source sees the same calls in the same order; frames the host skipped and a configuration change
    discard what was made for them."""
    def source(c, n, t):
        return np.full((c.chirps_per_frame, 2, 2, c.samples_per_chirp), (n * 7 + int(t * 1e4)) % 4096, np.uint16)

    def run(depth, prepare):
        emu, clock, t0 = triggered_10ms(frame_source=source, prepare_depth=depth)
        calls = []
        emu.frame_source = lambda c, n, t: calls.append((n, round(t - t0, 6))) or source(c, n, t)
        payloads = []
        for k in range(5):
            if prepare:
                made = 0
                while emu.prepare_next_frame():
                    made += 1
                assert made == (depth if k == 0 else 1)  # the lead refills one frame per frame sent
                assert len(emu.s.prepared) == depth
            clock.t = t0 + 0.010 * (k + 1)
            out = send(emu, 1, Rbas.get_frame_data(True))
            payloads.append(next(m.payload for m in out if m.payload[0] == 0x00 and len(m.payload) > 18))
        return emu, clock, t0, payloads, calls

    _, _, _, plain, plain_calls = run(1, False)
    emu, clock, t0, ahead, ahead_calls = run(3, True)
    assert ahead == plain
    assert ahead_calls[:5] == plain_calls and [n for n, _ in ahead_calls] == list(range(len(ahead_calls)))
    # the host comes 45 ms late: frames 5…7 were overwritten; 8 is synthesized afresh, the prepared ones dropped
    while emu.prepare_next_frame():
        pass
    assert [p[0][4] for p in emu.s.prepared] == [5, 6, 7]
    clock.t += 0.045
    out = send(emu, 1, Rbas.get_frame_data(True))
    assert frame_numbers(out) == [8] and emu.s.prepared == [] and emu.frames_overwritten == 3
    # a configuration change: what was prepared for the old chirp is never sent
    while emu.prepare_next_frame():
        pass
    send(emu, 1, Rbas.set_automatic_trigger(0))
    send(emu, 1, FrameFormat(64, 2, 3).encode())
    send(emu, 1, Rbas.set_automatic_trigger(10_000))
    assert emu.prepare_next_frame() and len(emu.s.prepared) == 1  # stale entries gone, the new run's first frame
    clock.t += 0.0101
    hdr, codes = decode_frame_message(next(m.payload for m in send(emu, 1, Rbas.get_frame_data(True))
                                           if m.payload[0] == 0x00 and len(m.payload) > 18))
    assert codes.shape == (2, 2, 2, 64) and hdr.frame_number == 0


@pytest.mark.parametrize("depth", [0, 65, 2.0, True])
def test_prepare_depth_is_checked(depth):
    with pytest.raises(ValueError, match="prepare_depth"):
        Position2GoEmulator(prepare_depth=depth)


def test_rejected_trigger_interval_stops_a_running_trigger():
    """The vendor firmware stops the timer (manual mode) before it checks the interval: a rejected interval leaves
    the board stopped, so the next configuration is not BUSY."""
    emu, _ = make()
    assert emu.triggered  # power-on trigger running
    too_short = emu.min_frame_interval_us() - 1
    assert send(emu, 1, Rbas.set_automatic_trigger(too_short)) == [StatusMessage(1, 0x0005)]
    assert not emu.triggered
    assert send(emu, 1, FrameFormat(32, 8, 3).encode())[-1] == StatusMessage(1, 0)


# --- timing: true acquisition instants, readout, crystal drift, USB-like link --------------------------------------
def test_acquisition_log_has_the_true_instants_with_readout_and_drift():
    emu, clock, t0 = triggered_10ms(readout_s=0.002, clock_drift_ppm=50.0)
    period = 0.010 * (1 + 50e-6)
    acq = 1 * 500e-6  # one chirp of 300 µs + 200 µs
    assert emu.trigger_period_s() == pytest.approx(period) and emu.acquisition_s() == pytest.approx(acq)
    send(emu, 1, Rbas.get_frame_data(True))
    assert emu.next_deadline() == pytest.approx(t0 + period + 0.002)  # chirps end at t0 + T, then readout
    clock.t = t0 + period + 0.0019
    assert frame_numbers(decode(emu.process())) == []
    clock.t = t0 + period + 0.002
    assert frame_numbers(decode(emu.process())) == [0]
    clock.t = t0 + 3 * period + 0.0021  # frames 1 and 2 ready: a non-blocking request gets frame 2
    assert frame_numbers(send(emu, 1, Rbas.get_frame_data(False))) == [2]
    a0, a2 = emu.acquisitions[-2], emu.acquisitions[-1]
    assert (a0.index, a2.index, a2.frame_number, a0.run) == (0, 2, 2, a2.run)
    assert a2.start_s == pytest.approx(t0 + 3 * period - acq, abs=1e-12)
    assert a2.mid_s == pytest.approx(a2.start_s + acq / 2, abs=1e-12)
    assert a2.ready_s == pytest.approx(t0 + 3 * period + 0.002, abs=1e-12)
    assert a2.sent_s == a2.arrival_s == clock.t  # instantaneous link
    runs = emu.trigger_runs
    send(emu, 1, Rbas.set_automatic_trigger(10_000))
    assert emu.trigger_runs == runs + 1


def test_manual_acquisition_is_logged_from_the_request():
    emu, clock = stopped()
    send(emu, 1, FrameFormat(32, 2, 3).encode())
    t = clock.t
    assert send(emu, 1, Rbas.get_frame_data(True)) == []
    clock.t = t + 0.001
    assert len(frame_numbers(decode(emu.process()))) == 1
    a = emu.acquisitions[-1]
    assert (a.run, a.index, a.start_s, a.mid_s) == (-1, -1, t, pytest.approx(t + 0.0005))


def send_late(emu, clock, payload):
    """Send to RBAS and read the reply 5 ms later (it comes through the emulated link)."""
    emu.receive(encode_payload_message(1, payload))
    clock.t += 0.005
    return decode(emu.read_output())


def test_link_delivers_each_message_after_its_transfer_time_in_order():
    emu, clock = make(link_bytes_per_s=100_000.0, link_latency_s=0.001)
    assert send_late(emu, clock, Rbas.set_automatic_trigger(0)) == [StatusMessage(1, 0)]
    assert send_late(emu, clock, FrameFormat(32, 1, 3).encode())[-1] == StatusMessage(1, 0)
    emu.receive(encode_payload_message(1, Rbas.set_automatic_trigger(10_000)))
    t0 = clock.t
    assert decode(emu.read_output()) == []  # even a status takes the link's latency
    clock.t += 0.0011
    assert decode(emu.read_output()) == [StatusMessage(1, 0)]
    assert frame_numbers(send(emu, 1, Rbas.get_frame_data(True))) == []
    clock.t = t0 + 0.010
    assert emu.process() == b""  # sent, still on its way
    frame_len = 4 + 18 + 32 * 2 * 2 * 3 // 2 + 2  # 1 chirp × 32 samples × 2 RX × I/Q at 12 bit
    arrive = t0 + 0.010 + frame_len / 100_000.0 + 0.001
    assert emu.acquisitions[-1].arrival_s == pytest.approx(arrive)
    assert emu.next_deadline() == pytest.approx(arrive)
    assert emu.prepare_next_frame() is False  # nothing synthesized while the link delivers
    clock.t = arrive - 1e-6
    assert emu.read_output() == b""
    clock.t = arrive + 0.0005  # the frame, then the temperature and the status behind it (160 µs more)
    out = decode(emu.read_output())
    assert frame_numbers(out) == [0] and out[-1] == StatusMessage(1, 0)


def test_link_jitter_is_seeded_and_bounded():
    def arrivals(seed):
        emu, clock = make(link_jitter_s=0.002, seed=seed)
        send_late(emu, clock, Rbas.set_automatic_trigger(0))
        send_late(emu, clock, FrameFormat(32, 1, 3).encode())
        emu.receive(encode_payload_message(1, Rbas.set_automatic_trigger(10_000)))
        t0 = clock.t
        for k in range(20):
            clock.t = t0 + 0.010 * (k + 1) + 1e-4
            send(emu, 1, Rbas.get_frame_data(False))
            clock.t += 0.005
            emu.read_output()
        return [a.arrival_s - a.ready_s for a in emu.acquisitions]  # sent 0.1 ms late: the link starts at ready

    a = arrivals(1)
    assert a == arrivals(1) and a != arrivals(2)
    assert min(a) >= 1e-4 and max(a) < 0.002 and np.std(a) > 2e-4 and sum(x > 1e-4 for x in a) > 15


def test_timing_options_are_validated():
    for kw, word in (({"readout_s": -1e-3}, "readout_s"), ({"clock_drift_ppm": float("nan")}, "clock_drift_ppm"),
                     ({"link_bytes_per_s": 0}, "link_bytes_per_s"), ({"link_latency_s": 2.0}, "link_latency_s"),
                     ({"link_jitter_s": -1.0}, "link_jitter_s")):
        with pytest.raises(ValueError, match=word):
            Position2GoEmulator(**kw)
