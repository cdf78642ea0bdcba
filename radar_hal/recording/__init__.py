"""The toolkit's radar recording format: an append-only MCAP file of raw frame payloads.

Specified in hw_docs/recording-format.md. In short: JSON-schema channels (readable by Foxglove and the ``mcap`` CLI),
one uncompressed chunk per message with a CRC, flushed to the OS after every message, so that a file cut at any
byte still yields every frame whose chunk is complete. ``close()`` adds an end message and the MCAP summary.

The payload stored per frame is the frame message payload exactly as the device sent it (byte 0 = 0x00, the 18-byte
header, the packed samples; protocol fact sheet §4.1); decoding it again gives the frame the driver delivered live.
Each frame also keeps its raw arrival time and the other inputs of its stamp (``timing``); the reader recomputes the
stamps with the driver's own ``radar_hal.timebase.FrameTimebase``, so replay gives the live stamps bit for bit.

Modules: ``mcap_io`` (the chunked, CRC-checked, crash-safe container and its damage-tolerant scan, shared with the
flight recordings of ``mifly.flight_recording``), ``schemas`` (format version 1: topics and JSON schemas),
``writer`` (:class:`RecordingWriter`), ``reader`` (:class:`RecordingReader`), ``capture`` (:func:`record`, live
drivers into a writer).
"""
from radar_hal.recording.capture import CaptureResult, record
from radar_hal.recording.mcap_io import MCAP_MAGIC, Damage, RecordingError
from radar_hal.recording.reader import RecordedFrame, RecordingReader, RecordingSummary
from radar_hal.recording.schemas import (CONFIG_SCHEMA, END_SCHEMA, END_TOPIC, FORMAT_NAME, FORMAT_VERSION,
                                         FRAME_SCHEMA, INFO_SCHEMA, INFO_TOPIC, PROFILE, config_topic, frame_topic)
from radar_hal.recording.writer import RecordingWriteError, RecordingWriter, check_writer_args

__all__ = ["RecordingWriter", "RecordingReader", "RecordedFrame", "RecordingSummary", "Damage", "RecordingError",
           "RecordingWriteError", "CaptureResult", "record", "check_writer_args", "FORMAT_NAME", "FORMAT_VERSION",
           "PROFILE", "MCAP_MAGIC", "INFO_TOPIC", "END_TOPIC", "frame_topic", "config_topic", "FRAME_SCHEMA",
           "CONFIG_SCHEMA", "INFO_SCHEMA", "END_SCHEMA"]
