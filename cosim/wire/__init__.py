"""The V2V wire format: messages as bytes, their check values, and reassembly under loss.

The public API: build packets with :func:`fragment` (or :func:`encode` for one
unfragmented record), size them with :func:`encoded_bits` and :func:`fit_k`, and read
them back with a :class:`Reassembler` (or :func:`decode`). Everything raises only
:class:`cosim.core.errors.PacketError` on bad input.

Modules: ``format`` (the byte layout, its constants, the packets and the bounds of
their values), ``sizes`` (exact bits, the largest k within a budget), ``pose``
(compact and full poses), ``checks`` (check values and value scans), ``erasure`` (the
Reed-Solomon code of whole messages' chunks), ``encoding``, ``decoding``, ``reassembly``.
"""

from cosim.core.errors import PacketError
from cosim.wire.decoding import decode, read_header
from cosim.wire.encoding import encode, fragment
from cosim.wire.format import (DEFAULT_MTU_BYTES, FRAGMENT_HEADER_BYTES, FRAGMENT_TAG, MAGIC,
                               MAX_BOX_SIZE_M, MAX_CENTRE_M, MAX_FEATURE_ABS, MAX_FRAGMENTED_K,
                               MAX_POSITION_M, MAX_TIMESTAMP_S, MAX_YAW_RAD, VERSION, BoxPacket,
                               Expected, Packet, QueryPacket)
from cosim.wire.reassembly import Reassembler, Received, reassemble
from cosim.wire.sizes import (check_codec, encoded_bits, fit_k, fit_mixed, fragment_count,
                              item_bytes, items_per_fragment)

__all__ = ["BoxPacket", "DEFAULT_MTU_BYTES", "Expected", "FRAGMENT_HEADER_BYTES",
           "FRAGMENT_TAG", "MAGIC", "MAX_BOX_SIZE_M", "MAX_CENTRE_M", "MAX_FEATURE_ABS",
           "MAX_FRAGMENTED_K", "MAX_POSITION_M", "MAX_TIMESTAMP_S", "MAX_YAW_RAD", "Packet",
           "PacketError", "QueryPacket", "Reassembler", "Received", "VERSION", "check_codec",
           "decode", "encode", "encoded_bits", "fit_k", "fit_mixed", "fragment",
           "fragment_count", "item_bytes", "items_per_fragment", "reassemble", "read_header"]
