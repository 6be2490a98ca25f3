"""Text from a stranger, made safe to print on a terminal: :func:`printable`.

A questioner (or a remote teacher) controls much of what the CLI prints — error messages,
its stderr tail, its name and parameters. Raw, that text can drive the terminal: clear it,
move the cursor to overwrite a line ("dry run ok"), write the clipboard (OSC 52), reorder
what is shown (bidi overrides). Every command that prints such text in its text format
passes it through :func:`printable`; ``--format json`` is safe as it is (``json.dumps``
escapes control characters).
"""

from __future__ import annotations

import re
import unicodedata

__all__ = ["printable"]

# C0 but newline and tab, DEL, C1; anything else of category Cc/Cf is found by the slow path
_CONTROL = re.compile(r"[\x00-\x08\x0b-\x1f\x7f-\x9f]")


def _escape(c: str) -> str:
    n = ord(c)
    return f"\\x{n:02x}" if n < 0x100 else f"\\u{n:04x}" if n < 0x10000 else f"\\U{n:08x}"


def printable(text: object) -> str:
    r"""``str(text)`` with every control and format character escaped (``\\x1b``, ``\\u202e``).

    Newlines and tabs are kept, so multi-line messages stay readable; everything else of
    Unicode category Cc (controls: ESC, CR, BEL, …) or Cf (format: bidi overrides,
    zero-width characters) is shown as a Python-style escape instead of acting on the
    terminal. Printable text, non-ASCII included, is unchanged.
    """
    s = str(text)
    s = _CONTROL.sub(lambda m: _escape(m.group()), s)
    if s.isascii():
        return s
    return "".join(_escape(c) if c not in "\n\t" and unicodedata.category(c) in ("Cc", "Cf")
                   else c for c in s)
