"""The bytes on the wire: the 48-byte message header and the 256-byte hello (gloo backend).

Header: magic, version, flags, channel id, kind (crc32 of the stream names), round, sender, the
channel's name fingerprint, graph hash, payload bytes. Hello: magic, version, dtype code, channel id,
sender, entries per vector, round, graph hash, the channel's name fingerprint, the settings as text.
"""
from __future__ import annotations

import struct

import torch

HEADER_MAGIC = 0xC0C02
HELLO_MAGIC = 0xC0C0E110
PROTOCOL_VERSION = 3  # 3: the channel's name fingerprint in the header and the hello
HEADER = struct.Struct("<IHHIIqIIqQ")
HEADER_BYTES = HEADER.size  # 48
HELLO = struct.Struct("<IHHIIQqqI212s")
HELLO_BYTES = HELLO.size  # 256
SETTINGS_BYTES = 212  # of the hello: the settings text, cut to this
FLAG_NON_FINITE = 1
DTYPE_CODES = {torch.float32: 1, torch.float64: 2, torch.float16: 3, torch.bfloat16: 4}
CODE_DTYPES = {v: k for k, v in DTYPE_CODES.items()}
_HEADER_FIELDS = ("magic", "version", "flags", "channel", "kind", "round", "sender", "channel_fingerprint",
                  "graph_hash", "nbytes")


def pack_header(channel: int, kind: int, round: int, sender: int, graph_hash: int, nbytes: int,
                flags: int = 0, fingerprint: int = 0) -> torch.Tensor:
    """One message header as a uint8 tensor (`channel` is the channel's id)."""
    raw = HEADER.pack(HEADER_MAGIC, PROTOCOL_VERSION, flags, channel, kind & 0xFFFFFFFF, round, sender,
                      fingerprint, graph_hash, nbytes)
    return torch.frombuffer(bytearray(raw), dtype=torch.uint8)


def unpack_header(buf: torch.Tensor) -> dict:
    return dict(zip(_HEADER_FIELDS, HEADER.unpack(bytes(buf[:HEADER_BYTES].tolist()))))
