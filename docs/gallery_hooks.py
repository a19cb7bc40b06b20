"""The gallery's hooks (sphinx-gallery): the arguments each example runs with and the figures it wrote.

A module of its own so that the configuration names them as strings and Sphinx can cache it.
"""

from __future__ import annotations

import os
import shutil
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
GENERATED = Path(__file__).resolve().parent / "_generated"

INPUTS = {"identify_your_telemetry": [str(ROOT / "examples" / "data" / "synthetic_openloop_100hz.npy")]}
"""Arguments an executed example is given before its options (sphinx-gallery defines no ``__file__``)."""


def output_folder(script: str | os.PathLike[str]) -> Path:
    """Where the example ``script`` writes its files during the build."""
    return GENERATED / Path(script).stem


def arguments(gallery_conf: dict[str, Any], script_vars: dict[str, Any]) -> list[str]:
    """Each executed example writes its files (the figures) into its own folder under _generated."""
    folder = output_folder(script_vars["src_file"])
    shutil.rmtree(folder, ignore_errors=True)
    return [*INPUTS.get(Path(script_vars["src_file"]).stem, []), "--out", str(folder)]


def written_figures(block: Any, block_vars: dict[str, Any], gallery_conf: dict[str, Any]) -> str:
    """The image scraper: the PNG files an example wrote (ttlqg draws without pyplot, which the default scrapes)."""
    from sphinx_gallery.scrapers import figure_rst

    folder = output_folder(block_vars["src_file"])
    shown = block_vars.setdefault("ttlqg_shown", set())
    paths = []
    for figure in sorted(folder.glob("*.png")) if folder.is_dir() else []:
        if figure.name in shown:
            continue
        shown.add(figure.name)
        destination = Path(next(block_vars["image_path_iterator"]))
        shutil.copyfile(figure, destination)
        paths.append(str(destination))
    return figure_rst(paths, gallery_conf["src_dir"])
