"""Untrusted text (an episode's instruction and folder name, a checkpoint's names, a client's
message) made safe to put into the viewer page's markdown, shown literally.

viser renders GUI markdown in the browser with react-markdown, GitHub-flavoured (remark-gfm), and
passes raw HTML through unsanitised (its ``rehypeRawDom``: ``<script>``, ``<style>``, ``<object>``,
``<meta http-equiv=refresh>`` all act); the server side also turns ``![..](path)`` into an image
read from disk (``_parse_markdown``). So every such string goes through
:func:`escape_markdown_html` before it joins the page's markdown.
"""

from __future__ import annotations

import re

# Every ASCII punctuation character: CommonMark lets each be backslash-escaped, and an escaped one
# is always literal text (no HTML, entity, emphasis, code, link, image, table cell or block marker).
_PUNCTUATION = re.compile(r"([!-/:-@\[-`{-~])")
# GFM autolinks ``www.``, ``http(s)://`` and ``a@b.c`` in the text *after* escapes are decoded, so
# a backslash does not stop them: an invisible WORD JOINER inside each pattern does.
_AUTOLINK = re.compile(r"(?i)(?<=www)(?=\.)|(?<=:)(?=//)|(?<=@)")
WORD_JOINER = "\u2060"


def _visible(char: str) -> str:
    """A character Python would not print (a control, a line or paragraph separator, a bidi
    override) as its escape, so it can neither end the markdown line nor reorder the text."""
    return char if char.isprintable() else char.encode("unicode_escape").decode("ascii")


def escape_markdown_html(text: str) -> str:
    """``text`` as markdown that viser shows as exactly these characters, all on one line: no
    element, link, image or formatting can come of it. Unprintable characters show as their
    escapes (``\\n``); a WORD JOINER (U+2060, invisible) breaks what GFM would autolink."""
    text = str(text)
    if not text.isprintable():
        text = "".join(map(_visible, text))
    text = _AUTOLINK.sub(WORD_JOINER, text)
    return _PUNCTUATION.sub(r"\\\1", text)
