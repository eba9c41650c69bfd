"""The one way to write an HTML report.

A report is a self-contained HTML file (images embedded as data URIs, plotly inlined once per
page, a data-URI favicon) so it opens offline, can be mailed, and survives moving folders.

    rep = Report("Cleaning report", subtitle="40 scans")
    rep.section("Summary").table(df).text("...")
    rep.image(png_bytes_or_path, caption="s000")
    rep.plotly(fig)
    rep.write("reports/clean.html")
"""
from __future__ import annotations

import base64
import html
import io
from pathlib import Path
from typing import Any, Iterable

from .io import write_text

_FAVICON = ("data:image/svg+xml;base64," + base64.b64encode(
    b'<svg xmlns="http://www.w3.org/2000/svg" viewBox="0 0 16 16"><circle cx="8" cy="8" r="7" fill="#3b6ea8"/></svg>'
).decode())

_CSS = """
body{font-family:system-ui,-apple-system,Segoe UI,Roboto,sans-serif;margin:0 auto;max-width:1200px;padding:1rem 2rem;color:#222}
h1{margin-bottom:.2rem} .sub{color:#666;margin-top:0}
h2{border-bottom:1px solid #ddd;padding-bottom:.2rem;margin-top:2rem}
table{border-collapse:collapse;font-size:.85rem;margin:.5rem 0}
th,td{border:1px solid #ddd;padding:.25rem .5rem;text-align:right} th{background:#f4f6f8}
td:first-child,th:first-child{text-align:left}
tr.fail td{background:#fde8e8}
.grid{display:flex;flex-wrap:wrap;gap:.6rem}
figure{margin:0;text-align:center;font-size:.8rem;color:#444}
figure img{border:1px solid #ccc;background:#fff}
.bad{color:#b00020;font-weight:600} .good{color:#1b7a2e;font-weight:600}
code{background:#f4f4f4;padding:0 .2rem}
"""


def _data_uri(image: bytes | str | Path | Any, mime: str = "image/png") -> str:
    if isinstance(image, (str, Path)):
        p = Path(image)
        data = p.read_bytes()
        mime = "image/jpeg" if p.suffix.lower() in (".jpg", ".jpeg") else "image/png"
    elif isinstance(image, (bytes, bytearray)):
        data = bytes(image)
    else:  # numpy image (H, W, 3|4) uint8
        data = encode_png(image)
    return f"data:{mime};base64,{base64.b64encode(data).decode()}"


def encode_png(img, fast: bool = False) -> bytes:
    """Encode an RGB(A) uint8 numpy image as PNG bytes.

    ``fast``: zlib level 3, for per-scan outputs (texture maps, QA pictures: ~20 % larger than
    level 6). The default is zlib's own level 6 without PIL's ``optimize`` pass: on the landmark
    report's 300 px ear pictures 27 ms instead of 268 ms for 76 KB instead of 72 KB (a 40-scan
    landmark report encodes 160 pictures), so reports stay small without the exhaustive search.
    """
    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(img).save(buf, format="PNG", compress_level=3 if fast else 6)
    return buf.getvalue()


def figure_png(fig, dpi: int = 100) -> bytes:
    """Render a matplotlib figure to PNG bytes and close it."""
    import matplotlib.pyplot as plt

    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=dpi, bbox_inches="tight")
    plt.close(fig)
    return buf.getvalue()


class Report:
    def __init__(self, title: str, subtitle: str = ""):
        self.title = title
        self.subtitle = subtitle
        self._parts: list[str] = []
        self._plotly_included = False

    # -- content -------------------------------------------------------------------------
    def section(self, title: str) -> "Report":
        self._parts.append(f"<h2>{html.escape(title)}</h2>")
        return self

    def text(self, text: str) -> "Report":
        self._parts.append(f"<p>{html.escape(text)}</p>")
        return self

    def html(self, raw: str) -> "Report":
        self._parts.append(raw)
        return self

    def table(self, df, float_format: str = "{:.3f}", fail_column: str | None = None,
              max_rows: int | None = None) -> "Report":
        """A pandas DataFrame (or list of dicts) as a table; rows where ``fail_column`` is
        falsy are highlighted."""
        import pandas as pd

        if not isinstance(df, pd.DataFrame):
            df = pd.DataFrame(list(df))
        if max_rows is not None:
            df = df.head(max_rows)
        cols = list(df.columns)
        rows = ['<div style="overflow-x:auto"><table><tr>' + "".join(f"<th>{html.escape(str(c))}</th>" for c in cols) + "</tr>"]
        for _, r in df.iterrows():
            cls = ' class="fail"' if fail_column is not None and not bool(r[fail_column]) else ""
            cells = []
            for c in cols:
                v = r[c]
                if isinstance(v, float):
                    s = "" if v != v else float_format.format(v)
                else:
                    s = str(v)
                cells.append(f"<td>{html.escape(s)}</td>")
            rows.append(f"<tr{cls}>" + "".join(cells) + "</tr>")
        rows.append("</table></div>")
        self._parts.append("\n".join(rows))
        return self

    def image(self, image, caption: str = "", width: int | None = None) -> "Report":
        w = f' width="{width}"' if width else ""
        cap = f"<figcaption>{html.escape(caption)}</figcaption>" if caption else ""
        self._parts.append(f'<figure><img src="{_data_uri(image)}"{w} alt="{html.escape(caption)}">{cap}</figure>')
        return self

    def gallery(self, items: Iterable[tuple[Any, str]], width: int = 200) -> "Report":
        """A wrapping grid of (image, caption) pairs."""
        self._parts.append('<div class="grid">')
        for img, cap in items:
            self.image(img, cap, width)
        self._parts.append("</div>")
        return self

    def matplotlib(self, fig, caption: str = "", width: int | None = None) -> "Report":
        return self.image(figure_png(fig), caption, width)

    def plotly(self, fig) -> "Report":
        """An interactive plotly figure; plotly.js is inlined once per page (works offline)."""
        include = not self._plotly_included
        self._plotly_included = True
        self._parts.append(fig.to_html(full_html=False, include_plotlyjs=include))
        return self

    # -- output --------------------------------------------------------------------------
    def render(self) -> str:
        sub = f'<p class="sub">{html.escape(self.subtitle)}</p>' if self.subtitle else ""
        body = "\n".join(self._parts)
        return (
            "<!DOCTYPE html>\n<html lang=\"en\"><head><meta charset=\"utf-8\">"
            f"<title>{html.escape(self.title)}</title><link rel=\"icon\" href=\"{_FAVICON}\">"
            "<meta name=\"viewport\" content=\"width=device-width, initial-scale=1\">"
            f"<style>{_CSS}</style></head><body><h1>{html.escape(self.title)}</h1>{sub}\n{body}\n"
            "</body></html>\n"
        )

    def write(self, path: str | Path) -> Path:
        return write_text(path, self.render())
