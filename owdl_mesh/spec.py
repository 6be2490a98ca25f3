"""The protocol's fixed vocabulary: every wire constant, defined once.

Import-light on purpose (stdlib only): the sandboxed questioner runtime, the localizers and
the mesh all read these names, and nothing here may pull in numpy, torch or zenoh.
``docs/protocol.md`` is the normative description of what they mean.
"""

from __future__ import annotations

import re
from typing import Any

__all__ = ["PROTO", "PROTOCOL_VERSION", "WIRE_VERSIONS", "OPS", "FEATURES", "KINDS", "KIND_RICHNESS", "ID_PATTERN",
           "MAX_QUESTION_ABS", "MAX_SOURCE_BYTES", "MAX_PARAMS_BYTES", "RRF_K", "RANK_DEPTH",
           "RECEIPT_WINDOW_S", "is_id"]

#: Magic of every envelope and frame (``{"proto": "owdl", ...}``).
PROTO = "owdl"
#: Version of the wire format and of the transfer protocol (card, budget, selection).
PROTOCOL_VERSION = 1
#: The envelope versions (``v``) a peer of this revision reads: 1, and 2 — the same requests
#: with a reply stream whose last data frame closes it (docs/protocol.md §5.1). A student
#: sends ``v = 2`` only to a teacher whose card lists ``wire2``.
WIRE_VERSIONS: tuple[int, ...] = (1, 2)
#: The requests a teacher answers.
OPS: tuple[str, ...] = ("localize", "transfer", "card", "receipt")
#: What a teacher of this revision supports beyond protocol version 1's first form, listed on
#: its card (``features``): ``receipt`` — it ledgers a reply as ``served`` and expects a
#: delivery receipt; ``deadline`` — it honours a transfer's ``deadline_s``; ``token`` — a
#: transfer names its student token (``student_token``), and only that token's end cancels it;
#: ``wire2`` — it answers a request of envelope version 2 with a wire v2 reply stream;
#: ``params-bin`` — a transfer's ``params`` may hold bytes (msgpack bin), e.g. the
#: ``lookalike`` questioner's binary view prior.
FEATURES: tuple[str, ...] = ("receipt", "deadline", "token", "wire2", "params-bin")
#: How many top-ranked places a reciprocal-rank question keeps (the k of the k-hot RRF), and
#: the k a teacher advertises on its card unless it is configured otherwise.
RRF_K = 10
#: How many places a ``ranks`` answer lists.
RANK_DEPTH = 10
#: How long a teacher keeps a ``served`` transfer open for its delivery receipt, in seconds;
#: after that a missing receipt counts as not delivered.
RECEIPT_WINDOW_S = 60.0
#: Answer kinds, richest first.
KINDS: tuple[str, ...] = ("probs", "ranks", "label")
#: Higher is richer: a teacher that offers probs can also answer ranks and labels.
KIND_RICHNESS: dict[str, int] = {"probs": 2, "ranks": 1, "label": 0}
#: Robot, fleet, requester, request and transfer ids: one Zenoh key chunk, no wildcards
#: or separators.
ID_PATTERN = r"^[A-Za-z0-9][A-Za-z0-9_.\-]{0,63}$"
_ID = re.compile(ID_PATTERN)


def is_id(value: Any) -> bool:
    """Whether ``value`` is an id: a ``str`` matching :data:`ID_PATTERN` in full (Python's
    ``$`` alone would also match before a trailing newline)."""
    return type(value) is str and _ID.fullmatch(value) is not None
#: The largest magnitude a question's value may have. Questions are reciprocal-rank feature
#: vectors (values in [0, 1]); far larger finite values overflow float32 inside a model and
#: come back as NaN or garbage answers, so every teacher refuses them (``data``).
MAX_QUESTION_ABS = 1e6
#: The largest questioner program, in bytes of UTF-8 (the one unit everywhere it is checked).
MAX_SOURCE_BYTES = 256 * 1024
#: The largest parameter map of a transfer, in bytes of its msgpack encoding. The biggest
#: built-in parameter, lookalike's view prior, is ≈ 6.5 KB; a probe sent a 7.9 MiB "prior"
#: and every one of 16 queued requests held its copy.
MAX_PARAMS_BYTES = 64 * 1024
