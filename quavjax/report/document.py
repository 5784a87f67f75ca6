"""The report writers: a list of Sections -> report.html, report.md, summary.json.

- ``report.html`` is self-contained: CSS inline, every figure embedded as a base64 PNG
  data URI, so the single file opens offline in any browser and can be mailed. Section text
  is CommonMark with pipe tables, converted by markdown-it-py with raw HTML off (``<`` is
  always shown, never parsed) and our URL policy: links to http(s), mailto, relative paths
  and #anchors, images from PNG data URIs and relative paths; any other link or image
  (javascript:, vbscript:, file:, data: links, external images) is shown as text.
- ``report.md`` holds the same text and tables and links the PNG files beside it.
- ``summary.json`` is machine-readable: run metadata, every section's ``data`` under
  ``sections.<key>``, the verdict list, and any extra top-level entries the caller gives
  (e.g. ``bound_check``). It is strict JSON: a non-finite float is written as ``null`` (so
  every number field holds a number or null, never a string), and the top-level
  ``non_finite`` object maps the JSON Pointer (RFC 6901) of each such value to what it was,
  ``"inf"``, ``"-inf"`` or ``"nan"`` (``strict_json``).

The "verdicts" section (``collect_verdicts``), wherever the caller puts it in the list, is
rendered first, right under the title: a reader sees every verdict before the details.

The writers compute nothing; they check that every figure a section names exists.
"""

from __future__ import annotations

import base64
import html
import json
import math
import os
import re
from typing import Any, Iterable, Sequence

from .section import Section, Table

__all__ = [
    "collect_verdicts",
    "format_value",
    "jsonable",
    "markdown_to_html",
    "strict_json",
    "summary_dict",
    "to_html",
    "to_markdown",
    "write_report",
]


# ----------------------------------------------------------------------------- values

from .._meta import jsonable, strict_json  # noqa: E402,F401  (the report's JSON: summary.json)



def format_value(v: Any) -> str:
    """A table cell: floats to 4 significant digits, None as a dash, lists comma-joined."""
    if v is None:
        return "—"
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if math.isnan(v):
            return "NaN"
        if math.isinf(v):
            return "∞" if v > 0 else "−∞"
        if v == 0:
            return "0"
        a = abs(v)
        if 1e-3 <= a < 1e5:
            s = f"{v:.4g}"
        else:
            s = f"{v:.3e}"
        return s
    if hasattr(v, "tolist") and callable(v.tolist):
        return format_value(v.tolist())
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(format_value(x) for x in v) + "]"
    return str(v)


# ----------------------------------------------------------------------------- checks


def _check(sections: Sequence[Section], outdir: str) -> None:
    keys = set()
    for s in sections:
        if not isinstance(s, Section):
            raise TypeError(f"the report takes quavjax.report.section.Section objects, got {type(s).__name__}")
        if s.key in keys:
            raise ValueError(f"two report sections share the key {s.key!r}")
        keys.add(s.key)
        for f in s.figures:
            p = os.path.join(outdir, f.path)
            if not os.path.isfile(p):
                raise FileNotFoundError(f"section {s.key!r} names figure {f.path!r}, which is not in {outdir}")
        for t in s.tables:
            for i, row in enumerate(t.rows):
                if len(row) != len(t.columns):
                    raise ValueError(
                        f"section {s.key!r}, table {t.caption!r}: row {i} has {len(row)} cells "
                        f"for {len(t.columns)} columns"
                    )


def collect_verdicts(sections: Iterable[Section]) -> Section:
    """One 'Verdicts' section listing every section's verdicts in plain words, in order."""
    lines, data = [], {}
    for s in sections:
        if s.key == "verdicts" or not s.verdicts:
            continue
        data[s.key] = list(s.verdicts)
        for v in s.verdicts:
            lines.append(f"{s.title}: {v}")
    # warnings first: a reader who stops after the first lines has seen them
    lines = [v for v in lines if _is_warning(v)] + [v for v in lines if not _is_warning(v)]
    text = ("Every verdict of the sections below, in one list (warnings first); each is stated again in its "
            "section, beside the numbers it rests on." if lines else "No section gave a verdict.")
    return Section(key="verdicts", title="Summary of verdicts", text=text, verdicts=lines, data=data)


def _is_warning(v: str) -> bool:
    return ": WARNING" in v[:200] or v.startswith("WARNING")


def _verdicts_first(sections: Sequence[Section]) -> list[Section]:
    secs = list(sections)
    return [s for s in secs if s.key == "verdicts"] + [s for s in secs if s.key != "verdicts"]


# ----------------------------------------------------------------------------- markdown


def to_markdown(sections: Sequence[Section], title: str, *, subtitle: str = "") -> str:
    sections = _verdicts_first(sections)
    out = [f"# {title}", ""]
    if subtitle:
        out += [subtitle, ""]
    out += ["Contents: " + " · ".join(f"[{s.title}](#{_anchor(s.key)})" for s in sections), ""]
    for s in sections:
        out += [f'<a id="{_anchor(s.key)}"></a>', "", f"## {s.title}", ""]
        if s.text:
            out += [s.text.strip(), ""]
        if s.verdicts and s.key != "verdicts":
            out += ["**Verdicts:**", ""] + [f"- {v}" for v in s.verdicts] + [""]
        elif s.key == "verdicts":
            out += [f"{i}. {v}" for i, v in enumerate(s.verdicts, 1)] + [""]
        for t in s.tables:
            out += _md_table(t) + [""]
        for f in s.figures:
            out += [f"![{_md_escape(f.caption)}]({f.path})", "", f"*{f.caption}*", ""]
    return "\n".join(out).rstrip() + "\n"


def _md_escape(s: str) -> str:
    return s.replace("[", "(").replace("]", ")").replace("\n", " ")


def _md_table(t: Table) -> list[str]:
    def cell(v):
        return format_value(v).replace("|", "\\|").replace("\n", " ")

    lines = [f"*{t.caption}*", ""] if t.caption else []
    lines.append("| " + " | ".join(cell(c) for c in t.columns) + " |")
    lines.append("|" + "|".join("---" for _ in t.columns) + "|")
    for row in t.rows:
        lines.append("| " + " | ".join(cell(v) for v in row) + " |")
    return lines


def _anchor(key: str) -> str:
    return "sec-" + re.sub(r"[^a-zA-Z0-9_-]+", "-", key)


# ----------------------------------------------------------------------------- html

_CSS = """
body{font-family:-apple-system,"Segoe UI",Roboto,"Helvetica Neue",Arial,sans-serif;
 color:#1b1b1b;background:#fff;margin:0;line-height:1.5;font-size:15px}
main{max-width:940px;margin:0 auto;padding:24px 28px 60px}
h1{font-size:26px;margin:8px 0 4px} h2{font-size:20px;margin:36px 0 8px;
 border-bottom:2px solid #e3e3e3;padding-bottom:4px} h3{font-size:16px;margin:18px 0 6px}
.sub{color:#555;margin:0 0 16px} nav{background:#f6f7f9;border:1px solid #e3e3e3;
 border-radius:6px;padding:8px 14px;margin:14px 0} nav a{margin-right:14px;white-space:nowrap}
code,pre{font-family:ui-monospace,SFMono-Regular,Menlo,Consolas,monospace;font-size:13px}
pre{background:#f6f7f9;border:1px solid #e3e3e3;border-radius:4px;padding:8px 10px;overflow-x:auto}
table{border-collapse:collapse;margin:8px 0 14px;font-size:13.5px;display:block;overflow-x:auto}
th,td{border:1px solid #d9d9d9;padding:3px 8px;text-align:right;vertical-align:top}
th{background:#f1f3f5;text-align:center} td:first-child{text-align:left}
caption{caption-side:top;text-align:left;font-style:italic;color:#444;padding:2px 0 4px}
figure{margin:14px 0 20px} figure img{max-width:100%;height:auto;border:1px solid #eee}
figcaption{font-size:13.5px;color:#333;margin-top:4px}
.verdicts{background:#f3f8f3;border-left:4px solid #2e7d32;padding:6px 14px 6px 30px;margin:10px 0}
.verdicts.all{background:#fbf8ef;border-left-color:#b58100}
"""


# Section text is CommonMark (markdown-it-py) with GFM pipe tables, raw HTML off: every "<" of
# the text is shown, never parsed. Links and images pass our own URL policy (_link_ok /
# _image_ok); one that fails is shown as its Markdown source text, not as a link or image.

# a scheme is letters, digits, "+", "-", "." before the first ":" (RFC 3986). markdown-it has
# decoded entities and percent-encoded whitespace and control characters before the policy
# sees a URL ("java&#9;script:" arrives as "java%09script:"); a relative path has no ":" in its
# first segment (RFC 3986 4.2), so that one is no relative path either and is refused.
_SCHEME = re.compile(r"^([a-zA-Z][a-zA-Z0-9+.\-]*):")
LINK_SCHEMES = ("http", "https", "mailto")
IMAGE_DATA_PREFIX = "data:image/png;base64,"
FOLD_CODE_LINES = 25  # a longer code block (the full config) folds away under <details>


def _relative(url: str) -> bool:
    """A path on this page's origin ("#anchor", "?q", "figure.png", "../x"): no ":" before the
    first "/", "?" or "#" (so no scheme), and not "//host..." (which takes the page's scheme:
    file:// for a report opened from disk)."""
    return ":" not in re.split(r"[/?#]", url, maxsplit=1)[0] and not url.startswith("//")


def _link_ok(url: str) -> bool:
    """The link policy: http(s) and mailto URLs, relative paths and #anchors; nothing else
    (no javascript:, vbscript:, file:, data:, ...)."""
    m = _SCHEME.match(url)
    return m.group(1).lower() in LINK_SCHEMES if m else _relative(url)


def _image_ok(url: str) -> bool:
    """The image policy: an embedded PNG (data:image/png;base64,...) or a relative path, so
    the page never fetches anything from elsewhere."""
    if _SCHEME.match(url):
        return url[: len(IMAGE_DATA_PREFIX)].lower() == IMAGE_DATA_PREFIX
    return _relative(url)


def _validate_link(url: str) -> bool:
    # markdown-it asks this of every link, image and reference definition without saying which
    # it is: let through what either policy allows; _enforce_policy then checks each by its own
    return _link_ok(url) or _image_ok(url)


def _text_token(content: str):
    from markdown_it.token import Token

    return Token("text", "", 0, content=content)


def _enforce_policy(state) -> None:
    """Core rule: a link whose href is no link URL (a data:image/png link, a reference defined
    for an image and used by a link) and an image whose src is no image URL (an external
    image) become their Markdown text; headings move down two levels (the page has h1, each
    section h2, so the text's "#" is h3)."""
    md = state.md
    for tok in state.tokens:
        if tok.type in ("heading_open", "heading_close"):
            tok.tag = f"h{min(int(tok.tag[1]) + 2, 6)}"
        if tok.type != "inline" or not tok.children:
            continue
        out, closing = [], None
        for child in tok.children:
            if child.type == "link_open" and not _link_ok(child.attrGet("href") or ""):
                closing = md.normalizeLinkText(child.attrGet("href") or "")
                out.append(_text_token("<" if child.markup == "autolink" else "["))
                continue
            if child.type == "link_close" and closing is not None:
                out.append(_text_token(">" if child.markup == "autolink" else f"]({closing})"))
                closing = None
                continue
            if child.type == "image" and not _image_ok(child.attrGet("src") or ""):
                out.append(_text_token(f"![{child.content}]({md.normalizeLinkText(child.attrGet('src') or '')})"))
                continue
            out.append(child)
        tok.children = out


def _fold_long(default):
    def render(self, tokens, idx, options, env):
        html_ = default(tokens, idx, options, env)
        n = len(tokens[idx].content.splitlines())
        if n > FOLD_CODE_LINES:
            html_ = f"<details><summary>show {n} lines</summary>{html_}</details>\n"
        return html_

    return render


_MD = None


def _md():
    """The converter, built once: CommonMark, raw HTML off, pipe tables on, our URL policy."""
    global _MD
    if _MD is None:
        from markdown_it import MarkdownIt

        md = MarkdownIt("commonmark", {"html": False}).enable("table")
        md.validateLink = _validate_link
        md.core.ruler.push("quavjax_policy", _enforce_policy)
        for name in ("fence", "code_block"):
            md.add_render_rule(name, _fold_long(md.renderer.rules[name]))
        _MD = md
    return _MD


def markdown_to_html(text: str) -> str:
    """Section text (CommonMark with GFM pipe tables) to HTML, by markdown-it-py with raw HTML
    off (every "<", ">" and "&" of the text is escaped). Headings start at h3 (``#``); a code
    block of more than FOLD_CODE_LINES lines folds under <details>. Links: http(s), mailto,
    relative paths and #anchors; images: embedded PNG data URIs and relative paths; any other
    link or image (javascript:, vbscript:, file:, data: links, external images) is shown as
    its Markdown text."""
    return _md().render(text.strip("\n")).rstrip("\n")


def _inline(s: str) -> str:
    """One line of inline Markdown (a verdict, a caption, the subtitle) to HTML, as above."""
    return _md().renderInline(s)


def _png_data_uri(path: str) -> str:
    with open(path, "rb") as fh:
        raw = fh.read()
    if not raw.startswith(b"\x89PNG\r\n\x1a\n"):
        raise ValueError(f"figure {path} is not a PNG file")
    return "data:image/png;base64," + base64.b64encode(raw).decode("ascii")


def _html_table(t: Table) -> str:
    h = "<table>"
    if t.caption:
        h += f"<caption>{_inline(t.caption)}</caption>"
    h += "<thead><tr>" + "".join(f"<th>{html.escape(str(c))}</th>" for c in t.columns) + "</tr></thead><tbody>"
    for row in t.rows:
        h += "<tr>" + "".join(f"<td>{html.escape(format_value(v))}</td>" for v in row) + "</tr>"
    return h + "</tbody></table>"


def to_html(sections: Sequence[Section], outdir: str, title: str, *, subtitle: str = "") -> str:
    """The self-contained page (figures read from outdir and embedded)."""
    sections = _verdicts_first(sections)
    body = [f"<h1>{html.escape(title)}</h1>"]
    if subtitle:
        body.append(f'<p class="sub">{_inline(subtitle)}</p>')
    body.append(
        "<nav>" + " ".join(f'<a href="#{_anchor(s.key)}">{html.escape(s.title)}</a>' for s in sections) + "</nav>"
    )
    for s in sections:
        body.append(f'<section id="{_anchor(s.key)}"><h2>{html.escape(s.title)}</h2>')
        if s.text:
            body.append(markdown_to_html(s.text))
        if s.verdicts:
            cls = "verdicts all" if s.key == "verdicts" else "verdicts"
            tag = "ol" if s.key == "verdicts" else "ul"
            body.append(
                f'<div class="{cls}"><{tag}>' + "".join(f"<li>{_inline(v)}</li>" for v in s.verdicts) + f"</{tag}></div>"
            )
        for t in s.tables:
            body.append(_html_table(t))
        for f in s.figures:
            uri = _png_data_uri(os.path.join(outdir, f.path))
            cap = html.escape(f.caption)
            body.append(f'<figure><img src="{uri}" alt="{cap}"><figcaption>{cap}</figcaption></figure>')
        body.append("</section>")
    return (
        "<!DOCTYPE html>\n<html lang=\"en\"><head><meta charset=\"utf-8\">"
        '<meta name="viewport" content="width=device-width, initial-scale=1">'
        f"<title>{html.escape(title)}</title><style>{_CSS}</style></head>"
        "<body><main>\n" + "\n".join(body) + "\n</main></body></html>\n"
    )


# ----------------------------------------------------------------------------- json


def summary_dict(sections: Sequence[Section], extra: dict | None = None) -> dict:
    out: dict[str, Any] = {}
    for k, v in (extra or {}).items():
        out[k] = v
    out["sections"] = {s.key: {"title": s.title, "verdicts": list(s.verdicts), "data": s.data} for s in sections}
    verdicts = [v for s in sections if s.key == "verdicts" for v in s.verdicts]
    if not verdicts:
        verdicts = [f"{s.title}: {v}" for s in sections for v in s.verdicts]
    out["verdicts"] = verdicts
    obj, non_finite = strict_json(out)
    obj["non_finite"] = non_finite
    return obj


# ----------------------------------------------------------------------------- all


def _atomic_write(path: str, text: str) -> None:
    tmp = path + ".tmp"
    with open(tmp, "w", encoding="utf-8") as fh:
        fh.write(text)
    os.replace(tmp, path)


def write_report(
    sections: Sequence[Section],
    outdir: str | os.PathLike,
    *,
    title: str = "quavjax report",
    subtitle: str = "",
    extra: dict | None = None,
    formats: Sequence[str] = ("html", "md", "json"),
) -> dict[str, str]:
    """Write report.html / report.md / summary.json (those in ``formats``) into outdir and
    return {format: path}. Everything is rendered in memory and checked first, then each
    file is written atomically, so a failure leaves no half-written report."""
    outdir = os.fspath(outdir)
    bad = set(formats) - {"html", "md", "json"}
    if bad:
        raise ValueError(f"report.formats: unknown format(s) {sorted(bad)}; allowed: html, md, json")
    sections = list(sections)
    _check(sections, outdir)
    rendered = {}
    if "html" in formats:
        rendered["html"] = ("report.html", to_html(sections, outdir, title, subtitle=subtitle))
    if "md" in formats:
        rendered["md"] = ("report.md", to_markdown(sections, title, subtitle=subtitle))
    if "json" in formats:
        s = summary_dict(sections, extra)
        rendered["json"] = ("summary.json", json.dumps(s, indent=2, allow_nan=False) + "\n")
    paths = {}
    for fmt, (name, text) in rendered.items():
        p = os.path.join(outdir, name)
        _atomic_write(p, text)
        paths[fmt] = p
    return paths
