"""Command-line options the benchmarks share: the low-rank solver's ranks and tolerance."""

from __future__ import annotations

import argparse
from collections.abc import Callable

from gwcnn_repro.gw.settings import GWSettings


def rank_type(allow_none: bool) -> Callable[[str], int | str | None]:
    """The parser of a ``--d-rank`` / ``--d0-rank`` value: 'auto' or a rank >= 1, and with
    ``allow_none`` also 'none' (the dense products: None)."""
    words = "'auto', 'none'" if allow_none else "'auto'"

    def parse(text: str) -> int | str | None:
        if text == "auto":
            return text
        if allow_none and text == "none":
            return None
        try:
            r = int(text)
        except ValueError:
            r = 0
        if r < 1:
            raise argparse.ArgumentTypeError(
                f"rank must be {words} or an integer >= 1, got {text!r}")
        return r

    return parse


def add_rank_args(p: argparse.ArgumentParser, d_help: str, d0_help: str,
                  allow_none: bool = False) -> None:
    """``--d-rank`` and ``--d0-rank`` (default 'auto', as ``profile=paper``) and ``--d-tol``."""
    parse = rank_type(allow_none)
    p.add_argument("--d-rank", type=parse, default="auto", help=d_help)
    p.add_argument("--d0-rank", type=parse, default="auto", help=d0_help)
    p.add_argument("--d-tol", type=float, default=GWSettings().d_rank_tol,
                   help="solver.d_rank_tol: the relative Frobenius error 'auto' allows")
