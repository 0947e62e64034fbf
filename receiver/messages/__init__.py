"""The message layer inside the paper's packets (issue 14, item 3).

The SPEC's physical framing (header ``11111``, stuffed data bits, trailer ``0``) is untouched;
this package decides what the data bits carry.  A named :class:`~receiver.messages.profile.Profile`
(packet length and redundancy) is the contract between ``occ-tx`` and ``occ-rx``:

    message  -> record   [msg id: 8][length: 16][bytes][CRC-32]            (codec.py)
    records  -> blocks   k data shards of p bits; first byte: where a record starts
    block    -> n shards Reed-Solomon over GF(256) per byte column (reedsolo), any k of n decode it
    shard    -> packet   [block seq: s][shard index: b][payload: p][packet CRC: r]

The receiver (:class:`~receiver.messages.codec.MessageReceiver`) filters packets by their CRC,
collects shards per block with a timeout and a bounded buffer, decodes a block once it holds k
shards (errors and erasures), suppresses duplicate shards, blocks and messages, and publishes a
message only when its CRC-32 matches.
"""

from receiver.messages.profile import PROFILES, Profile, ProfileError, get_profile  # noqa: F401
