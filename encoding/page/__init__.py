"""The one-page HTML report of an analysis (``p2v page``): sections in the protocol's order, figures that
answer the mouse, its CSS and JavaScript as package data; one self-contained file that opens offline.
"""
from __future__ import annotations

from .analysis_page import build_page, index_page, PageResult, read_inputs, write_page

__all__ = [
    "build_page",
    "index_page",
    "PageResult",
    "read_inputs",
    "write_page",
]
