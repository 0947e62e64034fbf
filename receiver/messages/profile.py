"""Named profiles of the message layer: the contract between ``occ-tx`` and ``occ-rx``.

A profile fixes how the data bits of the SPEC's packets are used:

    packet data bits (D) = block seq (s) + shard index (b) + payload (8 q) + packet CRC (r)

and the erasure code: every block of ``k`` data shards is sent as ``n`` shards (Reed-Solomon over
GF(256) per byte column), any ``k`` of which rebuild it.  The physical framing stays the SPEC's
(header 11111, one stuffed bit after every 3 data bits, trailer 0); only its length ``D`` is the
profile's.  :func:`model` computes, from the scene (lit rows, fps, chip time), how many whole
packets land per frame and the goodput a profile can reach: the profiles below were chosen with it
and then measured (docs/link.md).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

from receiver.phy.framing import Framing
from receiver.phy.link import LinkParams


class ProfileError(ValueError):
    """A profile that cannot work, or an unknown profile name."""


RECORD_OVERHEAD = 7  # bytes per message: id (1), length (2), CRC-32 (4)
MAX_MESSAGE_BYTES = 65535


@dataclass(frozen=True)
class Profile:
    name: str
    data_bits: int  # D: data bits of one SPEC packet (a multiple of 3: whole stuffing groups)
    seq_bits: int  # s: block sequence number, modulo 2**s
    index_bits: int  # b: shard index within a block (n <= 2**b)
    crc_bits: int  # r: per-packet CRC
    k: int  # data shards per block
    n: int  # shards sent per block (k data + n - k parity)
    max_message_bytes: int = 1024
    source_height: float = 0.75  # the lit fraction of the frame the profile was sized for

    def __post_init__(self) -> None:
        def bad(msg: str) -> None:
            raise ProfileError(f"profile {self.name!r}: {msg}")

        for f in ("data_bits", "seq_bits", "index_bits", "crc_bits", "k", "n", "max_message_bytes"):
            v = getattr(self, f)
            if not isinstance(v, int) or isinstance(v, bool) or v < 0:
                bad(f"{f} must be a non-negative integer, got {v!r}")
        if self.payload_bits <= 0 or self.payload_bits % 8:
            bad(f"payload bits D - s - b - r = {self.payload_bits} must be a positive multiple of 8")
        if not 1 <= self.seq_bits <= 8:
            bad(f"seq_bits must be 1-8, got {self.seq_bits}")
        if not 0 <= self.crc_bits <= 8:
            bad(f"crc_bits must be 0-8, got {self.crc_bits}")
        if not 1 <= self.k <= self.n <= min(255, 1 << self.index_bits):
            bad(f"need 1 <= k <= n <= min(255, 2**index_bits), got k={self.k} n={self.n}")
        if self.block_bytes < 2:
            bad("a block must hold at least 2 bytes (a pointer byte and data)")
        if not 1 <= self.max_message_bytes <= MAX_MESSAGE_BYTES:
            bad(f"max_message_bytes must be 1-{MAX_MESSAGE_BYTES}")
        Framing(data_bits=self.data_bits)  # raises for a framing that cannot work

    # -- sizes -------------------------------------------------------------
    @property
    def payload_bits(self) -> int:
        return self.data_bits - self.seq_bits - self.index_bits - self.crc_bits

    @property
    def payload_bytes(self) -> int:
        return self.payload_bits // 8

    @property
    def block_bytes(self) -> int:
        """Bytes of one block (k shards); its first byte is the record pointer."""
        return self.k * self.payload_bytes

    @property
    def block_data_bytes(self) -> int:
        return self.block_bytes - 1

    @property
    def framing(self) -> Framing:
        return Framing(data_bits=self.data_bits)

    def packet_us(self, link: LinkParams | None = None) -> float:
        link = link or LinkParams()
        return self.framing.chips * link.symbol_us

    def block_us(self, link: LinkParams | None = None) -> float:
        return self.n * self.packet_us(link)

    def blocks_for(self, message_bytes: int) -> int:
        """Blocks one message alone occupies (its record, padded to whole blocks)."""
        return math.ceil((message_bytes + RECORD_OVERHEAD) / self.block_data_bytes)

    def describe(self) -> str:
        return (f"profile {self.name}: {self.data_bits} data bits a packet (seq {self.seq_bits}, index "
                f"{self.index_bits}, payload {self.payload_bits}, CRC-{self.crc_bits}), blocks of "
                f"{self.k} of {self.n} shards ({self.block_data_bytes} bytes), messages up to "
                f"{self.max_message_bytes} bytes, sized for a source over {self.source_height:.0%} of the rows")

    def to_dict(self) -> dict:
        return asdict(self)


def model(profile: Profile, lit_rows: float, fps: float = 30.0, link: LinkParams | None = None) -> dict:
    """What a profile can carry through a scene, computed (not measured).

    A packet is decoded only when all of it lies inside one frame's lit rows, so over a random
    phase ``max(0, W / P - 1)`` whole packets land per frame (``W`` lit rows, ``P`` rows a packet);
    the rest fall across the source's edges or the blind time.  ``seen`` is the share of sent
    packets that land whole; a block decodes when ``k`` of its ``n`` shards land, so the profile
    needs ``n * seen`` comfortably above ``k``.
    """
    link = link or LinkParams()
    fr = profile.framing
    rows_pkt = fr.chips * link.rows_per_chip
    whole = max(0.0, lit_rows / rows_pkt - 1.0)
    sent = (1e6 / fps) / profile.packet_us(link)
    seen = whole / sent
    expected_shards = profile.n * seen
    block_s = profile.block_us(link) * 1e-6
    goodput = profile.block_data_bytes * 8 / block_s if expected_shards >= profile.k else 0.0
    raw = lit_rows * fps / 2 / link.rows_per_chip
    return {"rows_per_packet": rows_pkt, "whole_packets_per_frame": whole, "seen": seen,
            "expected_shards": expected_shards, "k": profile.k, "n": profile.n,
            "stream_goodput_bps": goodput, "ideal_goodput_bps": whole * profile.payload_bits * fps,
            "raw_limit_bps": raw}


def min_lit_rows(profile: Profile, fps: float = 30.0, link: LinkParams | None = None, margin: float = 1.0) -> float:
    """The fewest lit rows at which ``n * seen >= margin * k`` (by bisection on :func:`model`): how tall
    the LED must appear in the frame for the profile to deliver blocks."""
    lo, hi = 0.0, 100000.0
    if model(profile, hi, fps, link)["expected_shards"] < margin * profile.k:
        return math.inf
    for _ in range(60):
        mid = (lo + hi) / 2
        lo, hi = (mid, hi) if model(profile, mid, fps, link)["expected_shards"] < margin * profile.k else (lo, mid)
    return hi


FIT_LAYOUTS = ((18, 2), (27, 3), (36, 4), (45, 5))  # (data bits, CRC bits) with seq 2, index 6: payload 8/16/24/32


def fit_profile(lit_rows: float, fps: float = 30.0, link: LinkParams | None = None, margin: float = 1.25,
                n: int = 64) -> tuple[Profile, dict]:
    """The profile that maximises the computed goodput for a source over ``lit_rows`` rows: for each
    packet length of :data:`FIT_LAYOUTS`, ``k`` is the largest with ``n * seen >= margin * k``
    (``seen`` from :func:`model`).  Raises when no packet of these lengths lands whole."""
    best = None
    for d, r in FIT_LAYOUTS:
        probe = Profile("probe", data_bits=d, seq_bits=2, index_bits=6, crc_bits=r, k=2, n=n)
        seen = model(probe, lit_rows, fps, link)["seen"]
        k = min(n, int(n * seen / margin))
        if k < 1 or k * probe.payload_bytes < 2:
            continue
        prof = Profile(f"fit-d{d}-k{k}", data_bits=d, seq_bits=2, index_bits=6, crc_bits=r, k=k, n=n,
                       source_height=round(lit_rows / 1080, 3))
        m = model(prof, lit_rows, fps, link)
        if best is None or m["stream_goodput_bps"] > best[1]["stream_goodput_bps"]:
            best = (prof, m)
    if best is None:
        raise ProfileError(f"no packet of {', '.join(str(d) for d, _ in FIT_LAYOUTS)} data bits lands whole "
                           f"in {lit_rows:g} lit rows")
    return best


# Sized with model() for the paper's link (Ts 18.904 us, chip 94.5 us, 30 fps, 1080 rows) and
# then measured (docs/link.md): n * seen >= 1.25 k at the height each is meant for.
PROFILES: dict[str, Profile] = {p.name: p for p in (
    Profile("h90", data_bits=27, seq_bits=2, index_bits=6, crc_bits=3, k=16, n=64, source_height=0.90),
    Profile("h75", data_bits=27, seq_bits=2, index_bits=6, crc_bits=3, k=11, n=64, source_height=0.75),
    Profile("h50", data_bits=18, seq_bits=2, index_bits=6, crc_bits=2, k=6, n=64, source_height=0.50),
)}
DEFAULT_PROFILE = "h75"


def get_profile(name: str | Profile) -> Profile:
    if isinstance(name, Profile):
        return name
    try:
        return PROFILES[name]
    except KeyError:
        raise ProfileError(f"unknown profile {name!r} (choose from {', '.join(PROFILES)})") from None
