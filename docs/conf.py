"""Sphinx configuration of the dma_opt documentation (``make docs``; warnings are errors).

The API reference is generated from the docstrings: at every build, ``_generate_api`` writes one
page per public module of :mod:`dma_opt` (every module whose dotted name has no part starting
with ``_``) under ``docs/api/``, so a module added to the package appears without editing this
file.  Every ``docs/*.md`` page is in the table of contents (a glob in ``index.md``).
"""

from __future__ import annotations

import importlib
import pkgutil
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent / "src"))

import dma_opt

project = "dma_opt"
author = "the dma_opt authors"
copyright = "the dma_opt authors, MIT licence"
release = dma_opt.__version__
version = release

extensions = [
    "myst_parser",
    "sphinx.ext.autodoc",
    "sphinx.ext.mathjax",
    "sphinx.ext.viewcode",
    "numpydoc",
]
source_suffix = {".rst": "restructuredtext", ".md": "markdown"}
exclude_patterns = ["_build", "README.md"]
myst_enable_extensions = ["dollarmath", "amsmath"]
myst_heading_anchors = 3

autodoc_member_order = "bysource"
autodoc_typehints = "none"  # the numpydoc Parameters sections carry the types
autodoc_default_options = {"members": True, "show-inheritance": True}
numpydoc_show_class_members = False
numpydoc_class_members_toctree = False
numpydoc_xref_param_type = False
numpydoc_validation_checks: set[str] = set()

html_theme = "alabaster"
html_title = f"dma_opt {release}"
html_static_path: list[str] = []


def _public_modules() -> list[str]:
    names = ["dma_opt"]
    for info in pkgutil.walk_packages(dma_opt.__path__, prefix="dma_opt."):
        if any(part.startswith("_") for part in info.name.split(".")):
            continue
        names.append(info.name)
    return sorted(names)


def _generate_api() -> None:
    out = HERE / "api"
    out.mkdir(exist_ok=True)
    mods = _public_modules()
    wanted = {f"{m}.rst" for m in mods} | {"index.rst"}
    for old in out.glob("*.rst"):
        if old.name not in wanted:
            old.unlink()
    for m in mods:
        mod = importlib.import_module(m)
        is_pkg = hasattr(mod, "__path__")
        title = f"``{m}``"
        body = [title, "=" * len(title), "", f".. automodule:: {m}"]
        if is_pkg:  # a package page shows its docstring; its members live on the module pages
            body.append("   :no-members:")
        text = "\n".join(body) + "\n"
        page = out / f"{m}.rst"
        if not page.exists() or page.read_text() != text:
            page.write_text(text)
    index = ["API reference", "=============", "",
             "Generated from the docstrings of every public module (numpydoc format).", "",
             ".. toctree::", "   :maxdepth: 1", ""]
    index += [f"   {m}" for m in mods]
    text = "\n".join(index) + "\n"
    if not (out / "index.rst").exists() or (out / "index.rst").read_text() != text:
        (out / "index.rst").write_text(text)


_generate_api()
