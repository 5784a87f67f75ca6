"""The report writers: self-contained HTML, Markdown, strict summary.json, and a headless
Chromium rendering check (required in CI, where .ci/run installs Debian's chromium)."""

from __future__ import annotations

import base64
import json
import math
import os
import re
import shutil
import subprocess
import tempfile

import numpy as np
import pytest

from quavjax.report import document, style
from quavjax.report.section import Figure, Section, Table


def _draw(outdir, name="wave.png"):
    fig, ax = style.figure("full")
    t = np.linspace(0, 20, 400)
    ax.plot(t, np.exp(-0.3 * t) * np.sin(3 * t), label="e1_x")
    ax.plot(t, np.exp(-0.2 * t) * np.cos(2 * t), label="e1_y")
    ax.set_xlabel("t [s]")
    ax.set_ylabel("error [m]")
    ax.legend()
    return style.save(fig, outdir, name)


def _sections(outdir):
    return [
        Section(
            key="demo", title="Demo <section>", text="A paragraph with **bold**, `code` and <script>alert(1)</script>.\n\n"
            "- item one\n- item two\n\n| a | b |\n|---|---|\n| 1 | 2 |",
            figures=[Figure(_draw(outdir), "Two decaying errors")],
            tables=[Table("numbers", ["name", "value"], [["nan", math.nan], ["inf", math.inf], ["x", 0.000123456]])],
            verdicts=["bound held in 10/10 samples"],
            data={"rate": 0.5, "nan": math.nan, "inf": math.inf, "arr": np.arange(3), "f32": np.float32(1.5)},
        ),
    ]


@pytest.fixture(scope="module")
def report(tmp_path_factory):
    out = tmp_path_factory.mktemp("report")
    secs = _sections(out)
    secs.append(document.collect_verdicts(secs))
    paths = document.write_report(secs, out, title="Test report", extra={"bound_check": {"c_over_a": math.inf}})
    return out, paths


def test_writes_three_files(report):
    out, paths = report
    assert set(paths) == {"html", "md", "json"}
    for p in paths.values():
        assert os.path.getsize(p) > 200


def test_html_is_self_contained_and_images_decode(report):
    out, paths = report
    html = open(paths["html"], encoding="utf-8").read()
    srcs = re.findall(r'<img[^>]*\ssrc="([^"]+)"', html)
    assert len(srcs) == 1
    for s in srcs:
        assert s.startswith("data:image/png;base64,"), s[:40]
        raw = base64.b64decode(s.split(",", 1)[1])
        assert raw.startswith(b"\x89PNG\r\n\x1a\n")
    # nothing else is fetched from outside the page
    assert not re.search(r'(?:src|href)="(?!data:|#)[^"]*"', html.replace('href="#', 'href="#'))
    assert "<script>" not in html  # section text is escaped
    assert "&lt;script&gt;" in html
    assert "bound held in 10/10 samples" in html


def test_markdown_links_existing_figures(report):
    out, paths = report
    md = open(paths["md"], encoding="utf-8").read()
    links = re.findall(r"!\[[^\]]*\]\(([^)]+)\)", md)
    assert links
    for link in links:
        assert os.path.isfile(os.path.join(out, link)), link
    assert "| nan | NaN |" in md and "∞" in md


def test_summary_is_strict_json(report):
    out, paths = report
    text = open(paths["json"], encoding="utf-8").read()
    s = json.loads(text, parse_constant=lambda c: pytest.fail(f"non-strict JSON constant {c}"))
    d = s["sections"]["demo"]["data"]
    # a non-finite number is null (never a string), and non_finite says what each null was
    assert d["nan"] is None and d["inf"] is None and d["arr"] == [0, 1, 2] and d["f32"] == 1.5
    assert s["bound_check"]["c_over_a"] is None
    assert s["non_finite"] == {"/bound_check/c_over_a": "inf", "/sections/demo/data/nan": "nan",
                               "/sections/demo/data/inf": "inf"}
    assert '": "inf"' not in text.split('"non_finite"')[0]  # no value is the string "inf"
    assert s["verdicts"] == ["Demo <section>: bound held in 10/10 samples"]


def test_strict_json_pointers_and_inf_strings():
    obj, nf = document.strict_json({"a/b": [1.0, -math.inf, {"~": math.nan}], "s": "inf", "t": "text",
                                    "n": np.array([np.inf, 2.0])})
    assert obj == {"a/b": [1.0, None, {"~": None}], "s": None, "t": "text", "n": [None, 2.0]}
    assert nf == {"/a~1b/1": "-inf", "/a~1b/2/~0": "nan", "/s": "inf", "/n/0": "inf"}
    assert document.jsonable(math.inf) == "inf"  # the config listing keeps its spelling


def test_verdicts_summary_comes_first_with_warnings_first(tmp_path):
    secs = [Section("a", "A", text="a", verdicts=["fine"]),
            Section("b", "B", text="b", verdicts=["ok too", "WARNING: params.K was replaced"])]
    secs.append(document.collect_verdicts(secs))
    assert secs[-1].verdicts == ["B: WARNING: params.K was replaced", "A: fine", "B: ok too"]
    paths = document.write_report(secs, tmp_path, title="T")
    md = open(paths["md"], encoding="utf-8").read()
    assert re.findall(r"^## (.+)$", md, flags=re.M) == ["Summary of verdicts", "A", "B"]
    assert md.index("1. B: WARNING") < md.index("## A")
    html = open(paths["html"], encoding="utf-8").read()
    assert html.index("Summary of verdicts") < html.index("<h2>A</h2>")


def test_rates_print_significant_digits():
    from quavjax.report.mc import fmt_rate

    assert fmt_rate(3e-6) == "3e-06"  # a million-sample upper bound is not "0.0000"
    assert fmt_rate(0.0) == "0" and fmt_rate(1.0) == "1"
    assert fmt_rate(1 - 3e-6).startswith("0.999997")  # nor a lower bound near 1 "1.0000"
    assert fmt_rate(0.0457) == "0.0457" and fmt_rate(0.5) == "0.5000"
    for x in (1e-7, 2.5e-5, 0.01234, 0.3, 0.99, 0.99999, 1 - 1e-7):
        assert abs(float(fmt_rate(x)) - x) <= 0.006 * min(x, 1 - x)


def test_missing_figure_and_bad_table_refused(tmp_path):
    with pytest.raises(FileNotFoundError, match="nope.png"):
        document.write_report([Section("a", "A", figures=[Figure("nope.png", "x")])], tmp_path)
    with pytest.raises(ValueError, match="row 0 has 1 cells for 2 columns"):
        document.write_report([Section("a", "A", tables=[Table("t", ["x", "y"], [[1]])])], tmp_path)
    with pytest.raises(ValueError, match="share the key"):
        document.write_report([Section("a", "A"), Section("a", "B")], tmp_path)
    assert not any(p.name.startswith("report") for p in tmp_path.iterdir())  # nothing half-written


def test_markdown_subset():
    h = document.markdown_to_html("# T\n\npara *it* **b** [l](http://x)\n\n1. one\n2. two\n\n```\n<a>\n```")
    assert "<h3>T</h3>" in h and "<em>it</em>" in h and "<strong>b</strong>" in h
    assert re.search(r"<ol>\s*<li>one</li>\s*<li>two</li>\s*</ol>", h)  # markdown-it puts newlines between
    assert "&lt;a&gt;" in h and 'href="http://x"' in h


def _chromium():
    for name in ("chromium", "chromium-browser", "google-chrome"):
        p = shutil.which(name)
        if p:
            return p
    return None


def test_headless_chromium_renders_nonblank(report):
    exe = _chromium()
    if exe is None:
        if os.environ.get("QUAVJAX_REQUIRE_CHROMIUM") == "1":
            pytest.fail("chromium is required here (QUAVJAX_REQUIRE_CHROMIUM=1) but is not installed")
        pytest.skip("chromium is not installed (CI installs it with .ci/run)")
    out, paths = report
    shot = os.path.join(out, "shot.png")
    profile = tempfile.mkdtemp(prefix="qv-chromium-")
    cmd = [exe, "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
           "--disable-background-networking", "--disable-component-update", "--disable-sync",
           f"--user-data-dir={profile}", "--window-size=1000,1400", "--hide-scrollbars",
           f"--screenshot={shot}", "file://" + os.path.abspath(paths["html"])]
    try:
        subprocess.run(cmd, capture_output=True, timeout=90, check=False)
    finally:
        shutil.rmtree(profile, ignore_errors=True)
    assert os.path.isfile(shot), "chromium wrote no screenshot"
    import matplotlib.image as mpimg

    img = mpimg.imread(shot)[..., :3]
    assert img.shape[0] >= 500 and img.shape[1] >= 500
    nonwhite = (img.min(axis=-1) < 0.9).mean()
    assert img.std() > 0.03, f"blank screenshot (pixel std {img.std():.4f})"
    assert nonwhite > 0.02, f"almost nothing drawn ({nonwhite:.1%} non-white pixels)"
    # the embedded figure is drawn: its blue/orange line colours appear in the screenshot
    blue = np.abs(img - np.array([0x00, 0x72, 0xB2]) / 255).sum(-1) < 0.15
    assert blue.sum() > 50, "the embedded figure's curve is not visible"
