"""Messages to packet payloads and back (the layout is in ``receiver.messages``' docstring).

Transmitter: :func:`encode_messages` turns messages into the data bits of SPEC packets.
Receiver: :class:`MessageReceiver` takes decoded packets (``receiver.types.Packet``) in the order
the camera saw them and returns the messages they complete, each once.
"""

from __future__ import annotations

import json
import zlib
from collections import OrderedDict
from dataclasses import dataclass, field

import numpy as np
import reedsolo

from receiver.messages.crc import crc_bits
from receiver.messages.profile import RECORD_OVERHEAD, Profile, ProfileError, get_profile

NO_RECORD = 0xFF  # pointer byte of a block in which no record starts


class MessageError(ValueError):
    """A message the profile cannot carry (empty, too long, wrong type)."""


def _rs(profile: Profile) -> reedsolo.RSCodec:
    return reedsolo.RSCodec(nsym=profile.n - profile.k, nsize=255)


def _int_bits(value: int, width: int) -> np.ndarray:
    return np.array([(value >> (width - 1 - i)) & 1 for i in range(width)], dtype=np.uint8)


def _bits_int(bits: np.ndarray) -> int:
    v = 0
    for b in bits:
        v = (v << 1) | int(b)
    return v


# --------------------------------------------------------------------------- records and blocks
def record(message: bytes, msg_id: int) -> bytes:
    """``[id][length: 2][bytes][CRC-32 of id, length and bytes]``."""
    body = bytes([msg_id & 0xFF]) + len(message).to_bytes(2, "big") + message
    return body + zlib.crc32(body).to_bytes(4, "big")


def check_message(message, profile: Profile) -> bytes:
    if isinstance(message, str):
        message = message.encode("utf-8")
    if not isinstance(message, (bytes, bytearray)):
        raise MessageError(f"a message must be bytes or text, got {type(message).__name__}")
    if len(message) == 0:
        raise MessageError("the message is empty (a message needs at least 1 byte)")
    if len(message) > profile.max_message_bytes:
        raise MessageError(f"the message has {len(message)} bytes, more than profile {profile.name}'s "
                           f"limit of {profile.max_message_bytes}")
    return bytes(message)


def blocks_of(messages, profile: Profile, first_id: int = 0) -> list[bytes]:
    """The block contents (``block_bytes`` each) that carry ``messages`` back to back."""
    stream = bytearray()
    starts = []
    for i, m in enumerate(messages):
        starts.append(len(stream))
        stream += record(check_message(m, profile), first_id + i)
    size = profile.block_data_bytes
    n_blocks = -(-len(stream) // size)
    out = []
    for j in range(n_blocks):
        lo = j * size
        inside = [s - lo for s in starts if lo <= s < lo + size]
        pointer = inside[0] if inside else NO_RECORD
        chunk = bytes(stream[lo: lo + size])
        out.append(bytes([pointer]) + chunk + bytes(size - len(chunk)))  # zero padding: length 0
    return out


def shards_of(block: bytes, profile: Profile) -> list[bytes]:
    """``n`` shards of ``payload_bytes``: shards ``0..k-1`` are the block, the rest RS parity."""
    q = profile.payload_bytes
    k, n = profile.k, profile.n
    data = [block[i * q:(i + 1) * q] for i in range(k)]
    if n == k:
        return data
    rs = _rs(profile)
    cols = [rs.encode(bytes(d[c] for d in data)) for c in range(q)]
    return [bytes(cols[c][i] for c in range(q)) for i in range(n)]


def packet_bits(seq: int, index: int, payload: bytes, profile: Profile) -> np.ndarray:
    head = np.concatenate([_int_bits(seq % (1 << profile.seq_bits), profile.seq_bits),
                           _int_bits(index, profile.index_bits),
                           np.unpackbits(np.frombuffer(payload, dtype=np.uint8))])
    return np.concatenate([head, crc_bits(head, profile.crc_bits)])


def encode_messages(messages, profile: Profile | str, first_seq: int = 0, first_id: int = 0) -> list[str]:
    """Data bits (strings of 0/1, ``profile.data_bits`` each) of the packets that carry ``messages``.

    The list holds every block's ``n`` shards in order; a transmitter sends it once (a stream) or
    cyclically (a beacon): the receiver publishes each message once either way.
    """
    profile = get_profile(profile)
    messages = list(messages)
    if not messages:
        raise MessageError("no message to send")
    out = []
    for j, block in enumerate(blocks_of(messages, profile, first_id)):
        for i, shard in enumerate(shards_of(block, profile)):
            out.append("".join("1" if b else "0" for b in packet_bits(first_seq + j, i, shard, profile)))
    return out


# --------------------------------------------------------------------------- receiver
@dataclass(frozen=True)
class ParsedPacket:
    seq: int
    index: int
    payload: bytes


def parse_packet(data_bits: str, profile: Profile) -> ParsedPacket | None:
    """The fields of one packet, or None when its length or CRC is wrong."""
    if len(data_bits) != profile.data_bits or set(data_bits) - {"0", "1"}:
        return None
    b = np.frombuffer(data_bits.encode(), dtype=np.uint8) - ord("0")
    r = profile.crc_bits
    head = b[: b.size - r]
    if r and not np.array_equal(crc_bits(head, r), b[b.size - r:]):
        return None
    s, ib = profile.seq_bits, profile.index_bits
    index = _bits_int(head[s: s + ib])
    if index >= profile.n:
        return None
    return ParsedPacket(_bits_int(head[:s]), index, np.packbits(head[s + ib:]).tobytes())


@dataclass
class Message:
    """A reassembled message, published as one JSON line with ``"class": "message"``."""

    msg_id: int
    data: bytes
    frame: int
    timestamp_ns: int | None
    profile: str
    blocks: int = 1

    @property
    def data_hex(self) -> str:  # what a KISS serial sink sends
        return self.data.hex()

    def to_dict(self) -> dict:
        d = {"class": "message", "id": self.msg_id, "bytes": len(self.data), "data_hex": self.data.hex(),
             "frame": self.frame, "timestamp_ns": self.timestamp_ns, "profile": self.profile,
             "blocks": self.blocks}
        try:
            d["text"] = self.data.decode("utf-8")
        except UnicodeDecodeError:
            pass
        return d

    def to_json_line(self) -> str:
        return json.dumps(self.to_dict(), separators=(", ", ": ")) + "\n"


@dataclass
class _Pending:
    shards: dict[int, bytes] = field(default_factory=dict)
    first_ns: int = 0
    last_ns: int = 0
    tried: int = 0  # shard count at the last failed decode


@dataclass
class _Decoded:
    block: bytes
    shards: list[bytes]
    last_ns: int


@dataclass
class ReceiverStats:
    packets: int = 0
    bad_packets: int = 0  # wrong length or CRC
    duplicate_shards: int = 0
    blocks: int = 0
    failed_decodes: int = 0
    dropped_blocks: int = 0  # timed out or evicted before decoding
    messages: int = 0
    duplicate_messages: int = 0
    bad_records: int = 0  # CRC-32 or length wrong: never published
    gaps: int = 0


class MessageReceiver:
    """Packets in, messages out, each message once.

    Args:
        profile: the profile the transmitter uses (name or :class:`Profile`).
        timeout_s: a block's shards must arrive within this time of its first (default: its
            transmission time, 1.25 n packets, + 0.1 s): older shards belong to an earlier block
            with the same (wrapping) seq and are dropped; a decoded block is forgotten this long
            after its last copy was seen.
        max_pending: at most this many blocks wait for shards (the oldest is evicted).
        remember: message (id, CRC-32) pairs kept to suppress repeats of a cyclic transmitter
            (by count, not time: a beacon repeating one message for hours publishes it once).
    """

    def __init__(self, profile: Profile | str, timeout_s: float | None = None, max_pending: int | None = None,
                 remember: int = 64):
        self.profile = get_profile(profile)
        p = self.profile
        # a block's shards all arrive within its transmission (n packets) plus a frame or two
        self.timeout_ns = int(1e9 * (timeout_s if timeout_s is not None else 1.25 * p.block_us() * 1e-6 + 0.1))
        self.max_pending = max_pending if max_pending is not None else 1 << p.seq_bits
        if self.max_pending < 1:
            raise ProfileError("max_pending must be at least 1")
        self._rs = _rs(p) if p.n > p.k else None
        self._pending: OrderedDict[int, _Pending] = OrderedDict()
        self._decoded: dict[int, _Decoded] = {}
        self._last_seq: int | None = None  # seq of the last block appended to the stream
        self._partial = bytearray()  # a record whose head has been seen, waiting for its blocks
        self._recent: OrderedDict[tuple[int, int], int] = OrderedDict()
        self._remember = remember
        self.stats = ReceiverStats()

    # -- packets ------------------------------------------------------------
    def push(self, packet) -> list[Message]:
        """One decoded packet (anything with ``data_bits``, ``frame``, ``timestamp_ns``)."""
        self.stats.packets += 1
        t = int(packet.timestamp_ns or 0)
        self.expire(t)
        pp = parse_packet(packet.data_bits, self.profile)
        if pp is None:
            self.stats.bad_packets += 1
            return []
        done = self._decoded.get(pp.seq)
        if done is not None and done.shards[pp.index] == pp.payload:
            done.last_ns = t  # a copy of a block already decoded: nothing new
            self.stats.duplicate_shards += 1
            return []
        pend = self._pending.get(pp.seq)
        if pend is not None and t - pend.first_ns > self.timeout_ns:
            # older than one block's transmission: shards of an earlier block with the same seq
            del self._pending[pp.seq]
            self.stats.dropped_blocks += 1
            pend = None
        if pend is None:
            if len(self._pending) >= self.max_pending:
                self._pending.popitem(last=False)
                self.stats.dropped_blocks += 1
            pend = self._pending[pp.seq] = _Pending(first_ns=t)
        else:
            self._pending.move_to_end(pp.seq)
        if pp.index in pend.shards:
            self.stats.duplicate_shards += 1
            if pend.shards[pp.index] == pp.payload:
                pend.last_ns = t
                return []
        pend.shards[pp.index] = pp.payload  # a later copy replaces a differing one
        pend.last_ns = t
        if len(pend.shards) < self.profile.k or len(pend.shards) <= pend.tried:
            return []
        block = self._decode(pend)
        if block is None:
            pend.tried = len(pend.shards)
            self.stats.failed_decodes += 1
            return []
        del self._pending[pp.seq]
        self._decoded[pp.seq] = _Decoded(block, shards_of(block, self.profile), t)
        self.stats.blocks += 1
        return self._append(pp.seq, block, packet)

    def _decode(self, pend: _Pending) -> bytes | None:
        p = self.profile
        q = p.payload_bytes
        if self._rs is None:
            return b"".join(pend.shards[i] for i in range(p.k)) if len(pend.shards) == p.k else None
        erasures = [i for i in range(p.n) if i not in pend.shards]
        cols = []
        for c in range(q):
            word = bytearray(pend.shards.get(i, b"\0" * q)[c] for i in range(p.n))
            try:
                msg, _, errata = self._rs.decode(word, erase_pos=erasures)
            except reedsolo.ReedSolomonError:
                return None
            # errors corrected beyond the erasures must leave at least one spare check symbol
            errors = len(set(errata) - set(erasures))
            if len(erasures) + 2 * errors >= p.n - p.k and errors:
                return None
            cols.append(msg)
        return bytes(cols[c][i] for i in range(p.k) for c in range(q))

    # -- the record stream --------------------------------------------------
    def _append(self, seq: int, block: bytes, packet) -> list[Message]:
        p = self.profile
        contiguous = self._last_seq is not None and seq == (self._last_seq + 1) % (1 << p.seq_bits)
        self._last_seq = seq
        pointer, data = block[0], block[1:]
        out: list[Message] = []
        if self._partial and contiguous:
            head = data if pointer == NO_RECORD else data[:pointer]
            out += self._feed(head, packet)
            if pointer == NO_RECORD:
                return out  # the record goes on in the next block (or was completed / refused)
        elif self._partial:
            self.stats.gaps += 1
        self._partial = bytearray()
        if pointer == NO_RECORD or pointer >= len(data):
            return out
        pos = pointer
        while pos < len(data):
            if pos + 3 > len(data):  # the length runs into the next block
                self._partial = bytearray(data[pos:])
                break
            length = int.from_bytes(data[pos + 1: pos + 3], "big")
            if length == 0:  # padding to the block's end
                break
            total = length + RECORD_OVERHEAD
            if pos + total <= len(data):
                out += self._record(bytes(data[pos: pos + total]), packet)
                pos += total
            else:
                self._partial = bytearray(data[pos:])
                break
        return out

    def _feed(self, more: bytes, packet) -> list[Message]:
        self._partial += more
        if len(self._partial) < 3:
            return []
        total = int.from_bytes(self._partial[1:3], "big") + RECORD_OVERHEAD
        if total - RECORD_OVERHEAD > self.profile.max_message_bytes or total - RECORD_OVERHEAD == 0:
            self.stats.bad_records += 1
            self._partial = bytearray()
            return []
        if len(self._partial) >= total:
            rec = bytes(self._partial[:total])
            self._partial = bytearray()
            return self._record(rec, packet)
        return []

    def _record(self, rec: bytes, packet) -> list[Message]:
        body, crc = rec[:-4], int.from_bytes(rec[-4:], "big")
        length = int.from_bytes(body[1:3], "big")
        if zlib.crc32(body) != crc or length == 0 or length > self.profile.max_message_bytes:
            self.stats.bad_records += 1
            return []
        key = (body[0], crc)
        t = int(packet.timestamp_ns or 0)
        if key in self._recent:
            self._recent[key] = t
            self._recent.move_to_end(key)
            self.stats.duplicate_messages += 1
            return []
        self._recent[key] = t
        while len(self._recent) > self._remember:
            self._recent.popitem(last=False)
        self.stats.messages += 1
        return [Message(body[0], body[3:], int(packet.frame), packet.timestamp_ns, self.profile.name,
                        blocks=-(-len(rec) // self.profile.block_data_bytes))]

    # -- time -----------------------------------------------------------------
    def expire(self, now_ns: int) -> None:
        """Drop blocks that waited longer than the timeout for shards, forget old decoded blocks."""
        limit = now_ns - self.timeout_ns
        for seq in [s for s, pd in self._pending.items() if pd.first_ns < limit]:
            del self._pending[seq]
            self.stats.dropped_blocks += 1
        for seq in [s for s, d in self._decoded.items() if d.last_ns < limit]:
            del self._decoded[seq]

    @property
    def pending_blocks(self) -> int:
        return len(self._pending)
