"""CAN I/O wing: DBC loading, channel map, decode, encode, input validity."""
from .database import DBC_ENV_VAR, CanIoError, DatabaseError, default_dbc_path, load_database
from .decode import (
    FLAG_ERROR,
    FLAG_EXTENDED,
    FLAG_FD,
    FLAG_REMOTE,
    DecodeCounters,
    DecodedFrame,
    DecodedMessage,
    FrameDecoder,
    LogArrays,
    LogReadError,
    MissingMessagesError,
    decode_bulk,
    frames_to_arrays,
    read_log,
    require_messages,
)
from .encode import (
    EncodeStats,
    EstimatorMode,
    OutputEncoder,
    crc8_sae_j1850,
    encode_bulk,
    encode_sensor_frame,
)
from .signals import (
    ALL_CHANNELS,
    CORNERS,
    DEFAULT_CHANNEL_MAP,
    OPTIONAL_CHANNELS,
    REQUIRED_CHANNELS,
    ChannelMap,
    ChannelMapError,
    ChannelSpec,
)
from .validity import StaleBits, ValidityConfig, ValidityStatus, ValidityTracker, bits_to_names, channel_bit

__all__ = [
    "DBC_ENV_VAR", "CanIoError", "DatabaseError", "default_dbc_path", "load_database",
    "FLAG_ERROR", "FLAG_EXTENDED", "FLAG_FD", "FLAG_REMOTE",
    "DecodeCounters", "DecodedFrame", "DecodedMessage", "FrameDecoder", "LogArrays", "LogReadError",
    "MissingMessagesError", "decode_bulk", "frames_to_arrays", "read_log", "require_messages",
    "EncodeStats", "EstimatorMode", "OutputEncoder", "crc8_sae_j1850", "encode_bulk", "encode_sensor_frame",
    "ALL_CHANNELS", "CORNERS", "DEFAULT_CHANNEL_MAP", "OPTIONAL_CHANNELS", "REQUIRED_CHANNELS",
    "ChannelMap", "ChannelMapError", "ChannelSpec",
    "StaleBits", "ValidityConfig", "ValidityStatus", "ValidityTracker", "bits_to_names", "channel_bit",
]
