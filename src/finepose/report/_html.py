"""What every finepose HTML report shares: the Agg pyplot, embedded PNG images and the page frame.

Reports are single self-contained files (figures embedded as base64 PNG), so one file can be mailed
or archived with a run and still show everything.
"""

from __future__ import annotations

import base64
import html
import io
from pathlib import Path

__all__ = ["pyplot", "png_bytes", "img_tag", "head"]


def pyplot():
    """``matplotlib.pyplot`` on the non-interactive Agg backend (no display needed)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def png_bytes(fig, dpi: int = 100) -> bytes:
    """The figure rendered as PNG bytes."""
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=dpi)
    return buf.getvalue()


def img_tag(png) -> str:
    """An ``<img>`` element embedding ``png`` (PNG bytes, or the path of a PNG file)."""
    data = png if isinstance(png, bytes) else Path(png).read_bytes()
    return f'<img src="data:image/png;base64,{base64.b64encode(data).decode("ascii")}" style="max-width:100%">'


def head(title: str, *, width_px: int = 1100, cell_padding: str = "3px 6px") -> str:
    """The start of a report page up to ``<body>``: ``title`` (escaped here), one style for all reports."""
    return (f'<!doctype html><html><head><meta charset="utf-8"><title>{html.escape(title)}</title>\n'
            f"<style>body{{font-family:sans-serif;max-width:{width_px}px;margin:2em auto}}"
            "table{border-collapse:collapse}\n"
            f"td,th{{border:1px solid #ccc;padding:{cell_padding};text-align:right}}</style></head><body>\n")
