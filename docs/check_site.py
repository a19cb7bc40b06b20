"""Check the built documentation site's navigation; ``make docs`` runs it after the build.

Run: python docs/check_site.py docs/_build/html

What a reader met before (issue 47, at 1400 px): the guide's seven pages in the top bar
wrapped it onto three rows, and each guide page's "Section Navigation" was empty. Now:

* the top bar holds three entries (Guide, Examples, API reference) on every page;
* every page of a section lists every page of that section in its side bar;
* every page loads the site's stylesheet (``_static/ttlqg.css``: the gallery's figures at
  the text's width).

Exits 1 with one line per failure.
"""

from __future__ import annotations

import sys
from html.parser import HTMLParser
from pathlib import Path, PurePosixPath

SECTIONS = ("guide", "auto_examples", "api")
"""The top bar's entries, each a folder with an ``index.html``."""


class _Page(HTMLParser):
    """The links of a page: those of the top bar, those of the side bar, and its stylesheets."""

    def __init__(self) -> None:
        super().__init__()
        self.top: set[str] = set()
        self.side: set[str] = set()
        self.styles: set[str] = set()
        self._navs: list[bool] = []  # one per open <nav>: whether it is the side bar's

    def handle_starttag(self, tag: str, attrs: list[tuple[str, str | None]]) -> None:
        attributes = dict(attrs)
        classes = (attributes.get("class") or "").split()
        if tag == "nav":
            self._navs.append("bd-docs-nav" in classes)
        elif tag == "a" and attributes.get("href") is not None:
            href = (attributes["href"] or "").split("#")[0]
            if "nav-link" in classes and "nav-internal" in classes:
                self.top.add(href)
            elif any(self._navs) and "reference" in classes and "internal" in classes:
                self.side.add(href)
        elif tag == "link" and attributes.get("rel") == "stylesheet":
            self.styles.add(PurePosixPath(attributes.get("href") or "").name.split("?")[0])

    def handle_endtag(self, tag: str) -> None:
        if tag == "nav" and self._navs:
            self._navs.pop()


def _read(path: Path) -> _Page:
    page = _Page()
    page.feed(path.read_text(encoding="utf-8"))
    return page


def _target(page: Path, href: str, site: Path) -> str:
    """A link's page relative to the site's root (``guide/setup.html``); ``#...`` is the page itself."""
    if not href:
        return page.resolve().relative_to(site.resolve()).as_posix()
    return (page.parent / href).resolve().relative_to(site.resolve()).as_posix()


def check(site: Path) -> list[str]:
    """Every failure of the navigation checks (module docstring), one line each."""
    failures = []
    if not (site / "index.html").exists():
        return [f"{site}: no index.html (build the site first: make docs)"]
    expected = {f"{section}/index.html" for section in SECTIONS}
    for section in SECTIONS:
        pages = sorted(p for p in (site / section).glob("*.html") if p.name not in ("index.html",))
        pages = [p for p in pages if not p.name.startswith(("sg_execution_times", "genindex"))]
        names = {p.relative_to(site).as_posix() for p in pages}
        for path in [site / "index.html", site / section / "index.html", *pages]:
            page = _read(path)
            where = path.relative_to(site).as_posix()
            top = {_target(path, href, site) for href in page.top}
            if top != expected:
                failures.append(f"{where}: the top bar links {sorted(top)}, not the three sections {sorted(expected)}")
            if "ttlqg.css" not in page.styles:
                failures.append(f"{where}: does not load _static/ttlqg.css")
            if path.parent.name == section and path in pages:
                side = {_target(path, href, site) for href in page.side}
                missing = names - side - {where}
                if missing:
                    failures.append(f"{where}: its side bar leaves out {sorted(missing)}")
    return failures


def main(argv: list[str]) -> int:
    site = Path(argv[1] if len(argv) > 1 else "docs/_build/html")
    failures = check(site)
    for line in failures:
        print(f"docs site: {line}", file=sys.stderr)
    return 1 if failures else 0


if __name__ == "__main__":
    sys.exit(main(sys.argv))
