"""The V2V wire format: messages as bytes, their check values, and reassembly under loss.

The public API: build packets with :func:`fragment` (or :func:`encode` for one
unfragmented record), size them with :func:`encoded_bits` and :func:`fit_k`, and read
them back with a :class:`Reassembler` (or :func:`decode`). Everything raises only
:class:`cosim.core.errors.PacketError` on bad input.
"""

from cosim.core.errors import PacketError
from cosim.wire.codec import (DEFAULT_MTU_BYTES, FRAGMENT_HEADER_BYTES, FRAGMENT_TAG, MAGIC,
                              MAX_FRAGMENTED_K, VERSION, BoxPacket, Packet, QueryPacket,
                              decode, encode, encoded_bits, fit_k, fragment, fragment_count,
                              item_bytes, items_per_fragment, read_header)
from cosim.wire.reassembly import Reassembler, Received, reassemble

__all__ = ["BoxPacket", "DEFAULT_MTU_BYTES", "FRAGMENT_HEADER_BYTES", "FRAGMENT_TAG", "MAGIC",
           "MAX_FRAGMENTED_K", "Packet", "PacketError", "QueryPacket", "Reassembler",
           "Received", "VERSION", "decode", "encode", "encoded_bits", "fit_k", "fragment",
           "fragment_count", "item_bytes", "items_per_fragment", "reassemble", "read_header"]
