"""The documentation site's navigation check (docs/check_site.py, run by ``make docs``) on small built sites."""

from __future__ import annotations

import importlib.util
from pathlib import Path

SECTIONS = {"guide": ("setup", "bench"), "auto_examples": ("one",), "api": ("core",)}


def _checker():
    spec = importlib.util.spec_from_file_location("check_site", Path(__file__).parents[1] / "docs" / "check_site.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _site(root: Path, *, top: tuple[str, ...] = ("guide", "auto_examples", "api"), side_leaves_out: str = "") -> Path:
    """A site shaped as pydata-sphinx-theme writes it: a top bar, a side bar per section, the stylesheet."""
    def page(path: Path, section: str | None) -> None:
        up = "../" if section else ""
        bar = "".join(f'<a class="nav-link nav-internal" href="{up}{s}/index.html">{s}</a>' for s in top)
        side = ""
        if section:
            links = "".join(f'<a class="reference internal" href="{name}.html">{name}</a>'
                            for name in SECTIONS[section] if name != side_leaves_out)  # fmt: skip
            side = f'<nav class="bd-docs-nav bd-links">{links}</nav>'
        sheet = f'<link rel="stylesheet" href="{up}_static/ttlqg.css?v=1" />'
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(f"<html><head>{sheet}</head><body><nav class='navbar'>{bar}</nav>{side}</body></html>")

    page(root / "index.html", None)
    for section, names in SECTIONS.items():
        page(root / section / "index.html", section)
        for name in names:
            page(root / section / f"{name}.html", section)
    return root


def test_a_site_with_three_sections_and_full_side_bars_passes(tmp_path):
    assert _checker().check(_site(tmp_path)) == []


def test_a_top_bar_of_pages_and_an_empty_side_bar_are_caught(tmp_path):
    checker = _checker()
    wide = checker.check(_site(tmp_path / "wide", top=("guide", "auto_examples", "api", "guide/setup")))
    assert wide and all("top bar" in line for line in wide)
    empty = checker.check(_site(tmp_path / "empty", side_leaves_out="bench"))
    assert any("guide/setup.html: its side bar leaves out ['guide/bench.html']" in line for line in empty)
    assert checker.main(["check_site.py", str(tmp_path / "missing")]) == 1
