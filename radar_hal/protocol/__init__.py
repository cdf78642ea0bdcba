"""Position2Go host protocol codec (no I/O): framing, stream decoding, sample packing, every command and reply."""
from .frame_message import (FRAME_HEADER_LEN, FrameHeader, decode_frame_header, decode_frame_iq,
                            decode_frame_message, encode_frame_message)
from .framing import (MAX_PAYLOAD, PAYLOAD_START, STATUS_START, TAIL, Message, PayloadMessage, StatusMessage,
                      StreamDecoder, decode_message, encode_payload_message, encode_status_message)
from .messages import (ENDPOINT_DESCRIPTIONS, ENDPOINT_TYPES, SUPPORTED_VERSIONS, AdcCalibration, AdcConfig,
                       AlgoCalibration, BandwidthPerSecond, ChirpDuration, DeviceInfo, DopplerConfig,
                       DriverVersion, DspSettings, EndpointInfo, EndpointList, Ep0, FftInfo, FirmwareInfo,
                       FlagState, FmcwConfig, FrameFormat, MinFrameInterval, PgaLevel, Radx, RangeThreshold,
                       Rbas, Rcal, Rdpl, Rfmc, Rind, Rp2g, Rtdc, Target, TargetList, Temperature, TxPower,
                       type_tag)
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
