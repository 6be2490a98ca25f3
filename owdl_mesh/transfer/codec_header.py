"""The header every sample-set codec writes and checks (a leaf: no codec, no SampleSet).

Every encoded sample set is one msgpack map that starts with the same fields::

    {"format": "owdl.sampleset", "codec": <name>, "v": 1, "kind": probs|ranks|label,
     "n_classes": C, "n": n, …the codec's own fields…}

:func:`header` writes them (in this order, so the bytes are fixed) and
:func:`check_header` refuses a map whose key set is not exactly the codec's, whose
version is not the int 1, whose ``n``/``n_classes`` are not sane integers (a bool is not
one) or whose ``kind`` is unknown (docs/protocol.md §4.4, §4.5). The codecs
(:mod:`owdl_mesh.transfer.samples` for ``plain``, :mod:`owdl_mesh.transfer.codec_compact`)
import this module; it imports neither, so the
codec table in :mod:`~owdl_mesh.transfer.samples` is built without an import cycle.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any, Protocol

from owdl_mesh.errors import DecodeError
from owdl_mesh.transfer.budget import KINDS

if TYPE_CHECKING:
    import numpy as np


class EncodableSet(Protocol):
    """What a codec reads of the set it encodes: a
    :class:`~owdl_mesh.transfer.samples.SampleSet` has these (so codecs need not import it,
    and samples.py, which imports the codecs, stays the one place that builds sets)."""

    @property
    def x(self) -> np.ndarray: ...

    @property
    def y(self) -> np.ndarray: ...

    @property
    def cls(self) -> np.ndarray: ...

    @property
    def source(self) -> np.ndarray: ...

    @property
    def kind(self) -> str: ...

    @property
    def n_classes(self) -> int: ...

    @property
    def n_inputs(self) -> int: ...

    def __len__(self) -> int: ...

__all__ = ["SAMPLESET_FORMAT", "header", "check_header"]

#: The ``format`` tag of every encoded sample set.
SAMPLESET_FORMAT = "owdl.sampleset"


def header(s: EncodableSet, codec: str) -> dict[str, Any]:
    """The common leading fields of ``s`` encoded with the codec named ``codec``."""
    return {"format": SAMPLESET_FORMAT, "codec": codec, "v": 1, "kind": s.kind,
            "n_classes": s.n_classes, "n": len(s)}


def check_header(obj: dict[str, Any], keys: set[str]) -> None:
    """Raise :class:`~owdl_mesh.errors.DecodeError` unless ``obj`` has exactly ``keys`` and a valid header."""
    if set(obj) != keys:
        raise DecodeError(f"sample set fields must be {sorted(keys)} (got {sorted(map(str, obj))})")
    v = obj.get("v")
    if type(v) is not int or v != 1:  # the int 1: True and 1.0 compare equal to it in Python
        raise DecodeError(f"unsupported sample-set version {v!r} (expected the int 1)")
    n, nc = obj.get("n"), obj.get("n_classes")
    if type(n) is not int or n < 0 or type(nc) is not int or not 0 < nc <= 1_000_000:
        raise DecodeError(f"sample set n / n_classes are invalid ({n!r}, {nc!r})")
    if obj.get("kind") not in KINDS:
        raise DecodeError(f"sample set kind must be one of {KINDS} (got {obj.get('kind')!r})")
