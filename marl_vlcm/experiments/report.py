"""Reports people look at: a Markdown report rendered to one self-contained HTML file, its plots embedded
as base64 PNG (``report.html`` beside ``report.md``; no file beside it is needed to view it)."""

from __future__ import annotations

import base64
import html
from pathlib import Path

from marl_vlcm.io import atomic_path

_STYLE = """
body { font-family: system-ui, -apple-system, "Segoe UI", sans-serif; max-width: 1100px; margin: 2em auto;
       padding: 0 1em; color: #222; line-height: 1.45; }
h1 { border-bottom: 2px solid #ddd; padding-bottom: .3em; }
h2 { margin-top: 1.8em; border-bottom: 1px solid #eee; }
table { border-collapse: collapse; margin: 1em 0; font-size: 0.9em; }
th, td { border: 1px solid #ccc; padding: 4px 8px; text-align: right; }
th { background: #f3f3f3; } td:first-child, th:first-child, td:nth-child(2), th:nth-child(2) { text-align: left; }
tr:nth-child(even) td { background: #fafafa; }
img { max-width: 100%; border: 1px solid #eee; margin: .5em 0; }
code { background: #f5f5f5; padding: 1px 4px; border-radius: 3px; }
"""


def embed_png(path: Path) -> str:
    """A ``data:`` URI of a PNG file."""
    return "data:image/png;base64," + base64.b64encode(path.read_bytes()).decode()


def markdown_to_html(markdown: str, base: Path, title: str) -> str:
    """Render ``markdown`` (tables included) to a standalone HTML page; every image it links to a PNG under
    ``base`` is embedded, so the page carries its plots."""
    from markdown_it import MarkdownIt

    parser = MarkdownIt("commonmark").enable("table")
    tokens = parser.parse(markdown)
    for token in tokens:
        for child in token.children or []:
            if child.type == "image":
                path = base / str(child.attrGet("src"))
                if path.suffix == ".png" and path.is_file():
                    child.attrSet("src", embed_png(path))
    body = parser.renderer.render(tokens, parser.options, {})
    return (f"<!DOCTYPE html>\n<html lang=\"en\"><head><meta charset=\"utf-8\"><title>{html.escape(title)}</title>"
            f"<style>{_STYLE}</style></head>\n<body>\n{body}</body></html>\n")


def write_reports(directory: Path, markdown: str, title: str) -> tuple[Path, Path]:
    """``report.md`` and ``report.html`` (plots embedded) in ``directory``, written atomically."""
    directory = Path(directory)
    md, page = directory / "report.md", directory / "report.html"
    with atomic_path(md) as tmp:
        tmp.write_text(markdown)
    with atomic_path(page) as tmp:
        tmp.write_text(markdown_to_html(markdown, directory, title))
    return md, page
