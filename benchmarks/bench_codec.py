"""Codec throughput: frame-message payloads decoded per second on one core (target ≥ 50 MB/s).

Measures ``decode_frame_message`` on the default frame (16 chirps × 64 samples × 2 RX, L = 6162 B) and the
largest one (16 × 256, L = 24594 B), the stream decoder (framing only) on a byte stream of such messages, and
the packer; the baseline is a per-sample pure-Python unpacker run in the same process.

Run: .venv/bin/python benchmarks/bench_codec.py [--seconds 1.0]
"""
from __future__ import annotations

import argparse
import os
import time

import numpy as np

from radar_hal.protocol import StreamDecoder, decode_frame_message, encode_frame_message, encode_payload_message
from radar_hal.protocol.packing import pack_12bit


def _rate(fn, nbytes: int, seconds: float) -> tuple[float, int]:
    n, t0 = 0, time.perf_counter()
    while True:
        fn()
        n += 1
        dt = time.perf_counter() - t0
        if dt >= seconds:
            return n * nbytes / dt / 1e6, n


def _python_unpack(payload: bytes) -> list[int]:
    out = []
    body = payload[18:]
    for i in range(0, len(body) - 2, 3):
        b0, b1, b2 = body[i], body[i + 1], body[i + 2]
        out.append(b0 | (b1 & 0x0F) << 8)
        out.append(b1 >> 4 | b2 << 4)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=1.0, help="measuring time per case, s")
    args = ap.parse_args()
    if hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {sorted(os.sched_getaffinity(0))[0]})  # one core
    rng = np.random.default_rng(0)
    print(f"numpy {np.__version__}; one core; {args.seconds:.1f} s per case")
    for chirps, samples in ((16, 64), (16, 256)):
        codes = rng.integers(0, 4096, (chirps, 2, 2, samples), dtype=np.uint16)
        payload = encode_frame_message(1, codes)
        assert np.array_equal(decode_frame_message(payload)[1], codes)
        mbps, n = _rate(lambda: decode_frame_message(payload), len(payload), args.seconds)
        print(f"decode_frame_message {chirps}x{samples} (L={len(payload)} B): {mbps:8.1f} MB/s"
              f"  ({n / args.seconds:,.0f} frames/s)")
        py_mbps, _ = _rate(lambda: _python_unpack(payload), len(payload), args.seconds / 2)
        print(f"  pure-Python per-sample baseline:        {py_mbps:8.2f} MB/s  -> vectorized x{mbps / py_mbps:,.0f}")
        pk_mbps, _ = _rate(lambda: pack_12bit(codes), len(payload), args.seconds)
        print(f"  pack_12bit (emulator side):             {pk_mbps:8.1f} MB/s")

        wire = b"".join(encode_payload_message(1, payload) + b"\x5b\x01\x00\x00" for _ in range(64))

        def frame_stream():
            dec = StreamDecoder()
            for i in range(0, len(wire), 4096):
                dec.feed(wire[i:i + 4096])
                while dec.pop() is not None:
                    pass

        sd_mbps, _ = _rate(frame_stream, len(wire), args.seconds)
        print(f"  StreamDecoder framing (4 KiB chunks):   {sd_mbps:8.1f} MB/s")

        def frame_stream_and_decode():
            dec = StreamDecoder()
            for i in range(0, len(wire), 4096):
                dec.feed(wire[i:i + 4096])
                while (m := dec.pop()) is not None:
                    if getattr(m, "payload", None):
                        decode_frame_message(m.payload)

        all_mbps, _ = _rate(frame_stream_and_decode, len(wire), args.seconds)
        print(f"  framing + frame decode end to end:      {all_mbps:8.1f} MB/s")


if __name__ == "__main__":
    main()
