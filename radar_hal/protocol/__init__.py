"""Position2Go host protocol codec (no I/O): framing, stream decoding, sample packing, every command and reply.

Commands and replies come one module per endpoint family — ``endpoint0`` (endpoint table, firmware info),
``radar_base`` (RBAS), ``rf_config`` (RFMC, RADX, RP2G, RDPL, RIND), ``target_detection`` (RCAL, RTDC) — as payload
encoders and typed frozen dataclasses. Units are the wire's (kHz, µs, ns, m°C, m dBm, cm, km/h); field names carry
them. Each reply dataclass has ``CODE`` (its message code), ``decode(payload)`` (MalformedReply unless code and exact
length match) and ``encode()`` (the payload as the device sends it; the emulator uses it). Request encoders live on
one class per endpoint type (``Ep0``, ``Rbas``, ``Rfmc``, ``Radx``, ``Rp2g``, ``Rdpl``, ``Rind``, ``Rcal``,
``Rtdc``) and return payload bytes; framing with the endpoint number is done by ``framing.encode_payload_message``.
Reference: position2go-protocol.md §3-§9.
"""
from .frame_message import (FRAME_HEADER_LEN, FrameHeader, decode_frame_header, decode_frame_iq,
                            decode_frame_message, encode_frame_message)
from .framing import (MAX_PAYLOAD, PAYLOAD_START, STATUS_START, TAIL, Message, PayloadMessage, StatusMessage,
                      StreamDecoder, decode_message, encode_payload_message, encode_status_message)
from .endpoint0 import (ENDPOINT_DESCRIPTIONS, ENDPOINT_TYPES, SUPPORTED_VERSIONS, EndpointInfo, EndpointList, Ep0,
                        FirmwareInfo, type_tag)
from .radar_base import (ChirpDuration, DeviceInfo, DriverVersion, FftInfo, FrameFormat, MinFrameInterval, Rbas,
                         Temperature, TxPower)
from .rf_config import (AdcConfig, BandwidthPerSecond, DopplerConfig, FlagState, FmcwConfig, PgaLevel, Radx, Rdpl, Rfmc,
                        Rind, Rp2g)
from .target_detection import (AdcCalibration, AlgoCalibration, DspSettings, RangeThreshold, Rcal, Rtdc, Target,
                               TargetList)
from .packing import pack_12bit, pack_bits, packed_size, unpack_12bit, unpack_bits

__all__ = [
    "FRAME_HEADER_LEN", "FrameHeader", "decode_frame_header", "decode_frame_iq", "decode_frame_message", "encode_frame_message",
    "MAX_PAYLOAD", "PAYLOAD_START", "STATUS_START", "TAIL", "Message", "PayloadMessage", "StatusMessage",
    "StreamDecoder", "decode_message", "encode_payload_message", "encode_status_message",
    "ENDPOINT_DESCRIPTIONS", "ENDPOINT_TYPES", "SUPPORTED_VERSIONS", "AdcCalibration", "AdcConfig",
    "AlgoCalibration", "BandwidthPerSecond", "ChirpDuration", "DeviceInfo", "DopplerConfig", "DriverVersion",
    "DspSettings", "EndpointInfo", "EndpointList", "Ep0", "FftInfo", "FirmwareInfo", "FlagState", "FmcwConfig",
    "FrameFormat", "MinFrameInterval", "PgaLevel", "Radx", "RangeThreshold", "Rbas", "Rcal", "Rdpl", "Rfmc",
    "Rind", "Rp2g", "Rtdc", "Target", "TargetList", "Temperature", "TxPower", "type_tag",
    "pack_12bit", "pack_bits", "packed_size", "unpack_12bit", "unpack_bits",
]
