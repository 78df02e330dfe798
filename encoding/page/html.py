"""The HTML pieces of the analysis page (:mod:`encoding.page.analysis_page`): escaping, embedded images, tables, and the
page's inline CSS and JavaScript. Plain string templates: the page needs no template engine, no web font,
no script from elsewhere, so it opens from ``file://`` with no network at all.
"""
from __future__ import annotations

import base64
import html
import io
import json
from importlib import resources
from pathlib import Path
from typing import Sequence

import numpy as np

# Widest an embedded PNG is kept (pixels): a page of ten figures stays well under a few MB.
MAX_IMAGE_WIDTH = 900


def esc(value) -> str:
    return html.escape(str(value), quote=True)


def png_data_uri(png: bytes) -> str:
    return "data:image/png;base64," + base64.b64encode(png).decode("ascii")


def figure_png(fig, dpi: float) -> bytes:
    """A matplotlib figure as PNG bytes at ``dpi`` (the dpi its pixel positions were read at)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    FigureCanvasAgg(fig)
    buffer = io.BytesIO()
    fig.savefig(buffer, format="png", dpi=dpi)
    return buffer.getvalue()


def downscaled_png(path: str | Path, max_width: int = MAX_IMAGE_WIDTH) -> bytes:
    """A PNG file, shrunk to ``max_width`` pixels wide when wider (Lanczos), re-encoded optimised."""
    from PIL import Image

    with Image.open(path) as image:
        image = image.convert("RGBA") if image.mode in ("P", "LA") else image.copy()
    if image.width > max_width:
        image = image.resize((max_width, round(image.height * max_width / image.width)), Image.LANCZOS)
    buffer = io.BytesIO()
    image.save(buffer, format="PNG", optimize=True)
    return buffer.getvalue()


def img(png: bytes, alt: str, **attrs) -> str:
    extra = "".join(f' {k.replace("_", "-")}="{esc(v)}"' for k, v in attrs.items())
    return f'<img src="{png_data_uri(png)}" alt="{esc(alt)}"{extra}>'


def figure(png: bytes, caption: str, **attrs) -> str:
    return f"<figure>{img(png, caption, **attrs)}<figcaption>{esc(caption)}</figcaption></figure>"


def json_script(element_id: str, value) -> str:
    """``value`` as a JSON data block; ``</`` escaped so no string can close the script element."""
    text = json.dumps(value, allow_nan=False, separators=(",", ":")).replace("</", "<\\/")
    return f'<script type="application/json" id="{esc(element_id)}">{text}</script>'


def table(header: Sequence[str], rows: Sequence[Sequence], sortable: bool = False, numeric: Sequence[bool] = (),
          caption: str = "", **attrs) -> str:
    """An HTML table; ``sortable`` makes each header a button that sorts by its column (numbers as numbers)."""
    numeric = list(numeric) + [False] * (len(header) - len(numeric))
    cls = ' class="sortable"' if sortable else ""
    extra = "".join(f' {k.replace("_", "-")}="{esc(v)}"' for k, v in attrs.items())
    head = "".join(f'<th{" class=num" if n else ""}>{esc(h)}</th>' for h, n in zip(header, numeric))
    body = "".join("<tr>" + "".join(_cell(v, n) for v, n in zip(row, numeric)) + "</tr>" for row in rows)
    cap = f"<caption>{esc(caption)}</caption>" if caption else ""
    return f"<table{cls}{extra}>{cap}<thead><tr>{head}</tr></thead><tbody>{body}</tbody></table>"


def _cell(value, numeric: bool) -> str:
    if not numeric:
        return f"<td>{esc(value)}</td>"
    if value is None or (isinstance(value, float) and not np.isfinite(value)):
        return '<td class="num" data-value="">–</td>'
    if isinstance(value, (int, np.integer)):
        text = str(value)
    else:
        text = value if isinstance(value, str) else (f"{value:.3g}" if abs(value) < 1e-3 and value else f"{value:.3f}")
    return f'<td class="num" data-value="{float(value)!r}">{esc(text)}</td>'


def markdown_table(markdown: str) -> str:
    """A Markdown pipe table (the report's table.md and friends) as HTML; other lines as paragraphs."""
    out, rows, paragraph = [], [], []

    def flush_rows():
        if rows:
            head, body = rows[0], [r for r in rows[1:] if not all(set(c) <= set("-:") for c in r)]
            numeric = [k >= 2 for k in range(len(head))]
            out.append("<table><thead><tr>" + "".join(f'<th{" class=num" if n else ""}>{esc(h)}</th>'
                                                      for h, n in zip(head, numeric))
                       + "</tr></thead><tbody>"
                       + "".join("<tr>" + "".join(f'<td{" class=num" if n else ""}>{esc(c)}</td>'
                                                  for c, n in zip(r, numeric)) + "</tr>" for r in body)
                       + "</tbody></table>")
            rows.clear()

    def flush_paragraph():
        if paragraph:
            out.append(f'<p class="caption">{esc(" ".join(paragraph))}</p>')
            paragraph.clear()

    for line in markdown.splitlines():
        line = line.strip()
        if line.startswith("|"):
            flush_paragraph()
            rows.append([c.strip() for c in line.strip("|").split("|")])
        else:
            flush_rows()
            if line and not line.startswith("#"):
                paragraph.append(line)
            else:
                flush_paragraph()
    flush_rows()
    flush_paragraph()
    return "\n".join(out)


def section(anchor: str, title: str, body: str) -> str:
    return f'<section id="{esc(anchor)}"><h2>{esc(title)}</h2>\n{body}\n</section>'


def definition_list(items: Sequence[tuple[str, str]]) -> str:
    """``(term, already-escaped HTML)`` pairs."""
    return "<dl>" + "".join(f"<dt>{esc(k)}</dt><dd>{v}</dd>" for k, v in items) + "</dl>"


def document(title: str, sections: Sequence[tuple[str, str, str]], subtitle: str = "") -> str:
    """The whole page: ``(anchor, title, body HTML)`` sections under a table of contents."""
    toc = "".join(f'<li><a href="#{esc(a)}">{esc(t)}</a></li>' for a, t, _ in sections)
    body = "\n".join(section(a, t, b) for a, t, b in sections)
    return (f'<!DOCTYPE html>\n<html lang="en"><head><meta charset="utf-8">'
            f'<meta name="viewport" content="width=device-width, initial-scale=1">'
            f"<title>{esc(title)}</title><style>{static_text('page.css')}</style></head>\n<body>"
            f"<header><h1>{esc(title)}</h1><p>{esc(subtitle)}</p><nav><ol>{toc}</ol></nav></header>\n"
            f'<main>{body}</main><div id="p2v-tip" role="tooltip" hidden></div>\n<script>{static_text("page.js")}</script></body></html>\n')



# Flatmap hover: each <img data-voxels="ID"> has a JSON block ID with its voxels' pixel centres (in the PNG's own
# pixels, read from matplotlib's transData at the saved dpi), the half side of a voxel's square, and per voxel
# its ROI, id, test r and best layer. p2v.voxelAt(ID, x, y) is the lookup; the mouse handler only displays it.


def static_text(name: str) -> str:
    """One of the page's package data files (``encoding/page/static/``: ``page.css``, ``page.js``), inlined."""
    return resources.files("encoding.page").joinpath("static", name).read_text(encoding="utf-8")
