"""The report's Markdown -> HTML (quavjax.report.document): markdown-it-py with raw HTML off and
our own URL policy. Links: http(s), mailto, relative paths, #anchors; images: embedded PNG data
URIs and relative paths; anything else is shown as text, never as a live link or image."""

from __future__ import annotations

import base64
import html as _html
import re
from html.parser import HTMLParser

import pytest

from quavjax.report import document
from quavjax.report.section import Figure, Section, Table

md = document.markdown_to_html
inline = document._inline

PNG_1PX = base64.b64encode(
    b"\x89PNG\r\n\x1a\n\x00\x00\x00\rIHDR\x00\x00\x00\x01\x00\x00\x00\x01\x08\x06\x00\x00\x00\x1f\x15\xc4\x89\x00\x00"
    b"\x00\rIDATx\x9cc\xf8\x0f\x00\x00\x01\x01\x00\x05\x18\xd8N\x00\x00\x00\x00IEND\xaeB`\x82").decode()


class _Attrs(HTMLParser):
    """Every start tag and its attributes, and the page's text."""

    def __init__(self):
        super().__init__(convert_charrefs=True)
        self.tags, self.text = [], []

    def handle_starttag(self, tag, attrs):
        self.tags.append((tag, dict(attrs)))

    handle_startendtag = handle_starttag

    def handle_data(self, data):
        self.text.append(data)


def _parse(h):
    p = _Attrs()
    p.feed(h)
    return p


def _urls(h):
    return [(t, a.get("href", a.get("src"))) for t, a in _parse(h).tags if "href" in a or "src" in a]


def test_the_converter_is_markdown_it_with_our_link_policy():
    m = document._md()
    assert type(m).__module__.startswith("markdown_it")
    assert m.options["html"] is False
    assert m.validateLink is document._validate_link  # the policy is ours, not the library's default


def test_a_javascript_link_is_not_live():
    h = md("[x](javascript:alert(1))")
    assert "<a" not in h and "javascript:" in _parse(h).text[0]  # shown as its text
    for src in ["[x](JavaScript:alert(1))", "[x](  javascript:alert(1) )", "[x](java&#115;cript:alert(1))",
                "[x](&#106;avascript:alert(1))", "[x](java&#9;script:alert(1))", "[x](<javascript:alert(1)>)",
                "<javascript:alert(1)>", "[x][r]\n\n[r]: javascript:alert(1)", "[x](vbscript:msgbox(1))",
                "[x](file:///etc/passwd)", "[x](data:text/html;base64,PHNjcmlwdD4=)",
                f"[x](data:image/png;base64,{PNG_1PX})", "[x](//evil.example/a)", "![x](https://evil.example/a.png)",
                "![x](javascript:alert(1))", "![x](data:image/svg+xml;base64,PHN2Zz4=)", "![x](file:///a.png)"]:
        h = md(src)
        assert _urls(h) == [], (src, h)
        assert "javascript:" not in re.sub(r">[^<]*<", "><", h).lower(), h  # nowhere outside text


def test_a_url_with_balanced_parentheses_is_kept_whole():
    h = md("See [Foo](https://en.wikipedia.org/wiki/Foo_(bar)) and more.")
    assert _urls(h) == [("a", "https://en.wikipedia.org/wiki/Foo_(bar)")]
    assert ">Foo</a> and more." in h  # nothing of the URL left over after the link


def test_allowed_links_and_images():
    h = md(f"[a](https://x.org/p?q=1&r=2) [b](http://x.org) [c](mailto:me@x.org) [d](#sec-bounds) "
           f"[e](figures/a.png) [f](../up.html) ![g](data:image/png;base64,{PNG_1PX}) ![h](fig.png) <https://auto.org>")
    assert _urls(h) == [("a", "https://x.org/p?q=1&r=2"), ("a", "http://x.org"), ("a", "mailto:me@x.org"),
                        ("a", "#sec-bounds"), ("a", "figures/a.png"), ("a", "../up.html"),
                        ("img", f"data:image/png;base64,{PNG_1PX}"), ("img", "fig.png"), ("a", "https://auto.org")]
    assert 'href="https://x.org/p?q=1&amp;r=2"' in h  # attribute escaped


def test_policy_functions():
    ok_link = ["https://a", "HTTP://a", "mailto:a@b", "#x", "a/b.png", "./a:b", "?q=a:b", "#a:b", ""]
    bad_link = ["javascript:x", "vbscript:x", "file:///x", "data:text/html,x", "data:image/png;base64,AA", "//h/x",
                "java%09script:x", "ftp://x", "a:b"]
    assert all(document._link_ok(u) for u in ok_link)
    assert not any(document._link_ok(u) for u in bad_link)
    assert document._image_ok("data:image/png;base64,AA") and document._image_ok("DATA:image/PNG;base64,AA")
    assert document._image_ok("fig.png")
    assert not any(document._image_ok(u) for u in ["https://x/a.png", "//x/a.png", "data:image/svg+xml,<svg>",
                                                   "data:text/html,x", "javascript:x", "file:///a.png"])


def test_raw_html_is_escaped():
    src = 'A <script>alert(1)</script> and <img src=x onerror=alert(1)> and <a href="javascript:x">y</a>.'
    for h in (md(src), inline(src), md("<script>\nalert(1)\n</script>")):
        assert "<script" not in h and "<img" not in h and "<a " not in h, h
        assert "&lt;script&gt;" in h


def test_text_is_escaped():
    h = md("a < b > c & d &amp; `x < y && z`")
    assert "a &lt; b &gt; c &amp; d &amp; <code>x &lt; y &amp;&amp; z</code>" in h


def test_a_table_renders_as_a_table():
    h = md("Before.\n\n| name | value |\n|---|---|\n| a \\| b | `1 < 2` |\n| **c** | 3 |\n\nAfter.")
    assert re.search(r"<table>\s*<thead>\s*<tr>\s*<th>name</th>\s*<th>value</th>", h)
    assert "<td>a | b</td>" in h and "<td><code>1 &lt; 2</code></td>" in h and "<td><strong>c</strong></td>" in h
    assert h.count("<tr>") == 3 and "<p>After.</p>" in h


def test_embedded_png_image_renders():
    h = md(f"![a figure](data:image/png;base64,{PNG_1PX})")
    (tag, attrs), = [t for t in _parse(h).tags if t[0] == "img"]
    assert attrs["src"] == f"data:image/png;base64,{PNG_1PX}" and attrs["alt"] == "a figure"
    assert base64.b64decode(attrs["src"].split(",", 1)[1]).startswith(b"\x89PNG")


def test_headings_lists_emphasis_and_code_as_before():
    h = md("# T\n\n## U\n\npara *it* **b** `c`\n\n- one\n- two\n\n1. x\n2. y\n\n```yaml\nk: <v>\n```")
    assert "<h3>T</h3>" in h and "<h4>U</h4>" in h  # section titles are h2: the text's # is h3
    assert "<em>it</em>" in h and "<strong>b</strong>" in h and "<code>c</code>" in h
    assert re.search(r"<ul>\s*<li>one</li>\s*<li>two</li>\s*</ul>", h)
    assert re.search(r"<ol>\s*<li>x</li>\s*<li>y</li>\s*</ol>", h)
    assert "k: &lt;v&gt;" in h and "<details>" not in h


def test_a_long_code_block_folds():
    h = md("```\n" + "\n".join(f"line {i}" for i in range(30)) + "\n```")
    assert h.startswith("<details><summary>show 30 lines</summary><pre><code>") and h.endswith("</details>")
    assert "line 29" in h
    assert "<details>" not in md("```\n" + "\n".join("x" * 25) + "\n```")


def test_inline_has_no_paragraph_and_keeps_the_policy():
    assert inline("**b** [l](https://x)") == '<strong>b</strong> <a href="https://x">l</a>'
    assert "<a" not in inline("[l](javascript:alert(1))")


# ----------------------------------------------------------------------------- a whole report


@pytest.fixture(scope="module")
def page(tmp_path_factory):
    from quavjax.report import style

    out = tmp_path_factory.mktemp("doc_html")
    fig, ax = style.figure("full")
    ax.plot([0, 1], [0, 1])
    name = style.save(fig, out, "line.png")
    text = ("Intro with [a live link](https://en.wikipedia.org/wiki/Foo_(bar)), [a bad one](javascript:alert(1)), "
            "a [jump](#sec-other) and <script>alert(2)</script>; 1 < 2 & 3 > 2.\n\n"
            "| metric | value |\n|---|---|\n| max_e1 | 0.5 |\n\n"
            f"![inline figure](data:image/png;base64,{PNG_1PX})\n\n- item\n\n```\ncode\n```")
    secs = [Section(key="demo", title="Demo & <friends>", text=text,
                    figures=[Figure(name, "A line <b>")],
                    tables=[Table("caption with [x](javascript:alert(3)) and **bold**", ["a", "b"], [["<i>", 1.5]])],
                    verdicts=["held: see [here](vbscript:x)", "WARNING: <script>alert(4)</script>"]),
            Section(key="other", title="Other", text="Back to [the demo](#sec-demo).")]
    secs.append(document.collect_verdicts(secs))
    paths = document.write_report(secs, out, title="T <x>", subtitle="sub [s](javascript:alert(5))")
    return open(paths["html"], encoding="utf-8").read()


def test_report_has_no_live_script_or_bad_url(page):
    p = _parse(page)
    assert not [t for t, _ in p.tags if t in ("script", "iframe", "object", "embed", "link")]
    for tag, attrs in p.tags:
        assert not any(k.startswith("on") for k in attrs), (tag, attrs)
        if "href" in attrs:
            assert document._link_ok(attrs["href"]), attrs
        if "src" in attrs:
            assert document._image_ok(attrs["src"]), attrs
    assert "javascript:" not in re.sub(r">[^<]*<", "><", page)  # only in text, never in markup
    for i in range(2, 6):
        assert f"alert({i})" in _html.unescape("".join(p.text))  # shown, escaped


def test_report_keeps_its_features(page):
    p = _parse(page)
    # self-contained: inline CSS, every image embedded, links only to this page or http(s)
    assert "<style>" in page and not [a for t, a in p.tags if t == "link"]
    srcs = [a["src"] for t, a in p.tags if t == "img"]
    assert len(srcs) == 2 and all(s.startswith("data:image/png;base64,") for s in srcs)
    # the contents line links every section's id
    ids = {a["id"] for t, a in p.tags if "id" in a}
    nav = page[page.index("<nav>"):page.index("</nav>")]
    anchors = re.findall(r'href="#([^"]+)"', nav)
    assert anchors == ["sec-verdicts", "sec-demo", "sec-other"] and set(anchors) <= ids
    assert '<a href="#sec-other">jump</a>' in page and '<a href="#sec-demo">the demo</a>' in page
    assert '<a href="https://en.wikipedia.org/wiki/Foo_(bar)">a live link</a>' in page
    assert re.search(r"<table>\s*<thead>\s*<tr>\s*<th>metric</th>", page)  # the text's table
    assert "<caption>caption with [x](javascript:alert(3)) and <strong>bold</strong></caption>" in page
    assert "<td>&lt;i&gt;</td>" in page and "<h2>Demo &amp; &lt;friends&gt;</h2>" in page
    assert "1 &lt; 2 &amp; 3 &gt; 2" in page and "<title>T &lt;x&gt;</title>" in page
    assert '<div class="verdicts all"><ol>' in page and "<figcaption>A line &lt;b&gt;</figcaption>" in page
