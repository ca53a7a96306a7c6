"""Text from data made safe to show: on a terminal, in Rich output and in Markdown.

Names and values that come from the user, from files or from a results store are data, not
formatting. Before one is printed or written:

- :func:`terminal_safe` shows control characters escaped, the way ``repr`` does (ESC as
  ``\\x1b``, a newline as ``\\n``): C0 and C1 controls, DEL, bidirectional controls, line
  and paragraph separators, and lone surrogates (the bytes of
  a file name that is not UTF-8, which would otherwise print as U+FFFD or fail to print).
  Nothing else changes, so an ordinary name prints verbatim.
- :func:`rich_safe` is :func:`terminal_safe` and then :func:`rich.markup.escape`, for text put
  into a Rich markup string (``[/]`` or ``[bold]`` in a file name print as they are). Where
  possible pass a :class:`rich.text.Text` (:func:`plain_text`) instead: it is never parsed.
- :func:`markdown_safe` is for a value written into Markdown (the report's ``index.md``): one
  line (a newline becomes a space), controls shown escaped, and the characters that make
  Markdown or HTML (backslash, ``* _ [ ] < > # | ~ $`` and backticks; ``_`` not inside a word)
  escaped with a backslash, so the value renders as the text it is: no heading, link, table
  cell break or ``<script>``.
"""

from __future__ import annotations

import re
import unicodedata
from typing import Any

_NAMED = {"\n": "\\n", "\r": "\\r", "\t": "\\t"}
_HIDDEN_CATEGORIES = frozenset({"Cc", "Cs", "Zl", "Zp"})
# Of the format characters (Cf) only those that reorder or hide text: zero-width joiners and
# soft hyphens belong to ordinary (emoji, Persian) names.
_BIDI_CONTROLS = frozenset(
    "\u061c\u200e\u200f\u202a\u202b\u202c\u202d\u202e\u2066\u2067\u2068\u2069\ufeff"
)
_LINE_BREAKS = re.compile(r"\r\n|[\n\r\x0b\x0c\x1c\x1d\x1e\x85\u2028\u2029]")
# An underscore inside a word ("MUJOCO_GL") cannot start or end emphasis: it stays as it is.
# ~ (strikethrough) and $ (GitHub's math) too.
_MARKDOWN_SPECIAL = re.compile(r"([\\`*\[\]<>#|~$]|(?<![0-9A-Za-z])_|_(?![0-9A-Za-z]))")


def _escaped(char: str) -> str:
    if char in _NAMED:
        return _NAMED[char]
    code = ord(char)
    if code <= 0xFF:
        return f"\\x{code:02x}"
    return f"\\u{code:04x}" if code <= 0xFFFF else f"\\U{code:08x}"


def terminal_safe(value: Any) -> str:
    """``str(value)`` with every control or invisible format character shown escaped."""
    text = str(value)
    if text.isprintable():  # the common case: nothing to do (spaces are printable)
        return text
    return "".join(_escaped(c) if _hidden(c) else c for c in text)


def _hidden(char: str) -> bool:
    return unicodedata.category(char) in _HIDDEN_CATEGORIES or char in _BIDI_CONTROLS


def rich_safe(value: Any) -> str:
    """:func:`terminal_safe`, then escaped for Rich markup."""
    from rich.markup import escape

    return escape(terminal_safe(value))


def plain_text(value: Any, **kwargs: Any) -> Any:
    """A :class:`rich.text.Text` of :func:`terminal_safe` ``value`` (never parsed as markup)."""
    from rich.text import Text

    return Text(terminal_safe(value), **kwargs)


def markdown_safe(value: Any, limit: int | None = None) -> str:
    """``value`` as literal Markdown text on one line (``limit``: at most that many characters
    of the value are kept, with "..." after a cut)."""
    text = terminal_safe(_LINE_BREAKS.sub(" ", str(value)))
    if limit is not None and len(text) > limit:
        text = text[: max(0, limit - 3)] + "..."
    return _MARKDOWN_SPECIAL.sub(r"\\\1", text)
