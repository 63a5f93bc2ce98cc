"""``escape_markdown_html``: hostile text, rendered by a CommonMark parser with raw HTML on (as
viser's client renders it), comes out as exactly that text: no element, link, image, entity or
formatting. (Autolinks, which only GFM makes, are pinned here by their breaker and in the browser
by tests/viewer/test_viewer.py.)"""

from __future__ import annotations

import html
import re

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from markdown_it import MarkdownIt

from vihe.viewer.markdown import WORD_JOINER, escape_markdown_html

# raw HTML passed through, GFM tables and strikethrough: what remark-gfm + rehypeRawDom interpret
RENDERER = MarkdownIt("commonmark", {"html": True}).enable(["table", "strikethrough"])

INJECTIONS = [
    '<script>alert("x")</script>',
    '<object data="data:text/html,<script>parent.alert(1)</script>"></object>',
    '<meta http-equiv="refresh" content="0;url=http://evil.example/">',
    '<img src="http://evil.example/x.png" onerror="alert(1)">',
    "<style>body { background: red }</style>",
    '<a href="javascript:alert(1)">click</a>',
    "<!-- comment --> <![CDATA[x]]> <?php x ?> <!DOCTYPE html>",
    "[click](javascript:alert(1)) [ref][1]\n\n[1]: javascript:alert(1)",
    "![x](http://evil.example/i.png) ![local](/etc/hostname)",
    "<https://evil.example> <me@evil.example>",
    "&lt;b&gt; &amp; &#60;script&#62; &#x3C;i&#x3E; &copy;",
    "`code` ``two `ticks` here`` ```fence",
    "a | b | c\n---|---|---\n1 | 2 | 3",
    "# heading\n> quote\n- item\n1. one\n    indented code\n***\n===",
    "**bold** __bold__ *it* _it_ ~~strike~~ \\*escaped\\* trailing backslash \\",
    "line\nbreak\r\n tab\t nul\x00 del\x7f bidi\u202eevil\u202c nbsp\xa0 separator\u2028 end",
    "x" * 100_000 + "<b>",
]


def _visible(text: str) -> str:
    """What the page must show: the text, its unprintable characters as their escapes."""
    return "".join(c if c.isprintable() else c.encode("unicode_escape").decode("ascii") for c in text)


def _rendered(markdown: str) -> str:
    """The inner HTML of the one paragraph ``markdown`` renders to."""
    out = RENDERER.render(markdown)
    assert out.startswith("<p>") and out.endswith("</p>\n") and out.count("<p>") == 1, out[:300]
    return out[3:-5]


@pytest.mark.parametrize("text", INJECTIONS, ids=range(len(INJECTIONS)))
def test_hostile_text_renders_as_itself(text):
    escaped = escape_markdown_html(text)
    inner = _rendered(f"before {escaped} after")
    assert "<" not in inner, inner[:300]  # no element at all: only text, its < and > as entities
    assert html.unescape(inner).replace(WORD_JOINER, "") == f"before {_visible(text)} after"


def test_pipes_stay_inside_their_table_cell():
    escaped = escape_markdown_html("a | b \\| c")
    out = RENDERER.render(f"| name | text |\n|---|---|\n| x | {escaped} |")
    assert re.findall(r"<td>(.*?)</td>", out) == ["x", "a | b \\| c"]


def test_what_gfm_would_autolink_is_broken_by_an_invisible_joiner():
    for text in ("www.evil.example", "WWW.evil.example", "https://evil.example/x", "http://e.x", "me@evil.example"):
        shown = html.unescape(_rendered(escape_markdown_html(text)))
        assert WORD_JOINER in shown and shown.replace(WORD_JOINER, "") == text
        # the patterns remark-gfm's autolink literals start from, none left whole
        assert "www." not in shown.lower() and "://" not in shown and not re.search(r"@[-\w]", shown)


def test_viser_reads_no_image_from_disk_for_escaped_markdown():
    from viser._gui_handles import _parse_markdown  # the server side of add_markdown / .content

    for text in ("![x](/etc/hostname)", "![x](data:image/png;base64,AAAA)", "![](relative.png)"):
        escaped = escape_markdown_html(text)
        assert _parse_markdown(escaped, None) == escaped


@settings(max_examples=300, deadline=None)
@given(st.text(alphabet=st.sampled_from("<>/&#;`|*_~[]()!:@.\\=\"' \n\tawhtps0123456789\x00\u202e"), max_size=60))
def test_any_text_renders_as_itself(text):
    inner = _rendered(f"a {escape_markdown_html(text)} b")
    assert "<" not in inner and html.unescape(inner).replace(WORD_JOINER, "") == f"a {_visible(text)} b"
