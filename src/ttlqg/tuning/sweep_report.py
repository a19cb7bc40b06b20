"""The HTML summary of a sweep: its table and where the LQG stands, file by file, in one self-contained page.

Two figures (PNG, inlined): LQG / integrator and LQG / floor per file and axis, one
point each (marker by delay), with the lines the targets are read against (1 and
1.05); then the LQG rows of the table, the failed cells with their errors, and the
whole table. Nothing is fetched from anywhere: the page can be mailed as it is.
"""

from __future__ import annotations

import base64
import html
import io
from pathlib import Path
from typing import Any

from .._version import __version__
from ..outputs import write_text

__all__ = ["write_sweep_report"]


def write_sweep_report(result: Any, path: str | Path) -> Path:
    """Write the summary of a :class:`~ttlqg.tuning.sweep.SweepResult` to ``path`` (atomically).

    Parameters
    ----------
    result : SweepResult
        A finished sweep.
    path : str or Path
        The HTML file.

    Returns
    -------
    Path
    """
    table = result.table
    lqg = table[(table["controller"] == "lqg") & table["error"].isna()]
    failed = table[table["error"].notna()]
    worse = lqg[lqg["ratio_to_integrator"] > 1.0]
    parts = [
        "<!doctype html><html><head><meta charset='utf-8'><title>ttlqg sweep</title>",
        "<style>body{font-family:sans-serif;max-width:70em;margin:2em auto;padding:0 1em}"
        "table{border-collapse:collapse;font-size:0.85em}td,th{border:1px solid #ccc;padding:2px 6px}"
        "th{background:#eee}.bad{color:#a00}</style></head><body><main>",
        "<h1>ttlqg sweep</h1>",
        f"<p>{table['file'].nunique()} file(s), {table['cell'].nunique()} cell(s) "
        f"({result.computed} computed now, {result.skipped} found finished, {result.failed} failed) "
        f"on {result.workers or 'no new'} Dask worker(s) in {result.seconds:.1f} s; "
        f"ttlqg {html.escape(__version__)}.</p>",
    ]
    if len(lqg):
        parts.append(
            f"<p>LQG against the tuned integrator: median {lqg['ratio_to_integrator'].median():.3f}, worst "
            f"{lqg['ratio_to_integrator'].max():.3f}; against the prediction floor: median "
            f"{lqg['ratio_to_floor'].median():.3f}, worst {lqg['ratio_to_floor'].max():.3f} "
            f"({int((lqg['ratio_to_floor'] > 1.05).sum())} of {len(lqg)} file-axis-delay rows above 1.05).</p>"
        )
    if len(worse):
        parts.append(f"<p class='bad'>The LQG is worse than the integrator on {len(worse)} row(s): see the table.</p>")
    if len(lqg):
        parts.append(_figure(lqg))
        shown = lqg[["file", "axis", "delay", "n_vibrations", "ar_order", "rms", "ratio_to_integrator",
                     "ratio_to_floor", "model_adequacy", "warnings"]]  # fmt: skip
        parts += ["<h2>LQG, file by file</h2>", shown.to_html(index=False, float_format=lambda v: f"{v:.4g}")]
    if len(failed):
        parts += [
            "<h2 class='bad'>Failed cells</h2>",
            failed[["file", "delay", "n_vibrations", "ar_order", "error"]].to_html(index=False),
        ]
    parts += [
        "<h2>Every row</h2>",
        table.drop(columns=["warnings"]).to_html(index=False, float_format=lambda v: f"{v:.4g}", na_rep=""),
        "</main></body></html>\n",
    ]
    path = Path(path)
    write_text(path, "\n".join(parts))
    return path


def _figure(lqg: Any) -> str:
    """LQG / integrator and LQG / floor per file and axis, as an inline PNG."""
    from matplotlib.figure import Figure  # no pyplot: the user's backend is left alone

    labels = sorted({f"{file} {axis}" for file, axis in zip(lqg["file"], lqg["axis"], strict=True)})
    position = {label: index for index, label in enumerate(labels)}
    figure = Figure(figsize=(10, 3.2 + 0.12 * len(labels)))
    for panel, (column, title) in enumerate(
        (("ratio_to_integrator", "LQG / integrator (RMS)"), ("ratio_to_floor", "LQG / prediction floor (RMS)"))
    ):
        ax = figure.add_subplot(1, 2, panel + 1)
        for delay, marker in zip(sorted(lqg["delay"].unique()), "os^vD<>", strict=False):
            part = lqg[lqg["delay"] == delay]
            ys = [position[f"{f} {a}"] for f, a in zip(part["file"], part["axis"], strict=True)]
            ax.scatter(part[column], ys, marker=marker, label=f"delay {delay}")
        ax.axvline(1.0, color="0.5", lw=0.8)
        if column == "ratio_to_floor":
            ax.axvline(1.05, color="#a00", lw=0.8, ls="--")
        ax.set_yticks(range(len(labels)), labels if panel == 0 else [""] * len(labels), fontsize=7)
        ax.set_title(title, fontsize=9)
        ax.legend(fontsize=7)
    figure.tight_layout()
    buffer = io.BytesIO()
    figure.savefig(buffer, format="png", dpi=100)
    encoded = base64.b64encode(buffer.getvalue()).decode("ascii")
    return (
        f"<img alt='LQG against the integrator and the floor, per file and axis' src='data:image/png;base64,{encoded}'>"
    )
