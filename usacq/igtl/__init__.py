"""OpenIGTLink: lossless transport over pyigtl codecs.

Codecs (:mod:`usacq.igtl.codec`, :mod:`usacq.igtl.sensor`) turn :class:`Message`
records into frames and back, header version 1 or 2 (metadata), CRC64 checked;
the transport (:mod:`usacq.igtl.transport`) moves them over TCP without dropping
any silently.  See ``docs/igtl.md``.
"""

from usacq.igtl.codec import (
    Content,
    Image,
    Message,
    PointElement,
    Points,
    RawContent,
    String,
    Transform,
    decode_body,
    decode_frame,
    encode_message,
)
from usacq.igtl.framing import (
    DEFAULT_PORT,
    HEADER_SIZE,
    BodyTooLargeError,
    CrcMismatchError,
    DecodeError,
    Header,
    HeaderError,
    ProtocolError,
    TruncatedMessageError,
    crc64,
    unpack_header,
)
from usacq.igtl.sensor import UNIT_NEWTON, UNIT_NEWTON_METER, Sensor, pack_unit, unpack_unit
from usacq.igtl.transport import (
    DEFAULT_MAX_BODY_SIZE,
    Client,
    ConnectionClosedError,
    LinkStats,
    NotConnectedError,
    ReceivedMessage,
    ReceivePolicy,
    SendTimeoutError,
    Server,
)

__all__ = [
    "DEFAULT_MAX_BODY_SIZE",
    "DEFAULT_PORT",
    "HEADER_SIZE",
    "UNIT_NEWTON",
    "UNIT_NEWTON_METER",
    "BodyTooLargeError",
    "Client",
    "ConnectionClosedError",
    "Content",
    "CrcMismatchError",
    "DecodeError",
    "Header",
    "HeaderError",
    "Image",
    "LinkStats",
    "Message",
    "NotConnectedError",
    "PointElement",
    "Points",
    "ProtocolError",
    "RawContent",
    "ReceivePolicy",
    "ReceivedMessage",
    "SendTimeoutError",
    "Sensor",
    "Server",
    "String",
    "Transform",
    "TruncatedMessageError",
    "crc64",
    "decode_body",
    "decode_frame",
    "encode_message",
    "pack_unit",
    "unpack_header",
    "unpack_unit",
]
