"""Every public function, method and class documents each of its parameters (numpydoc).

Modelled on python-control's ``docstrings_test.py``: walk every public module of ``dma_opt``
(no part of the dotted name starts with ``_``), take the public functions and classes defined
there (and the public methods of those classes), and require that every named parameter of the
signature appears in the ``Parameters`` section (for a class: of the class docstring, or in its
``Attributes`` for a dataclass), as parsed by ``numpydoc.docscrape``.  ``*args``/``**kwargs``
and ``self``/``cls`` are exempt; so is a callable without parameters.

Objects written before this rule are listed in ``docstring_debt.txt`` next to this file.  The
test fails when a new object breaks the rule, and also when a listed object has been fixed (so
the list only shrinks: delete its line).
"""

from __future__ import annotations

import importlib
import inspect
import pkgutil
from pathlib import Path

import pytest

import dma_opt

docscrape = pytest.importorskip("numpydoc.docscrape", reason="needs numpydoc: pip install "
                                "'dma_opt[docs]'")

DEBT_FILE = Path(__file__).with_name("docstring_debt.txt")


def _public_modules() -> list[str]:
    names = ["dma_opt"]
    for info in pkgutil.walk_packages(dma_opt.__path__, prefix="dma_opt."):
        if not any(part.startswith("_") for part in info.name.split(".")):
            names.append(info.name)
    return sorted(names)


def _params(target) -> list[str]:
    try:
        sig = inspect.signature(target)
    except (TypeError, ValueError):
        return []
    skip = (inspect.Parameter.VAR_POSITIONAL, inspect.Parameter.VAR_KEYWORD)
    return [n for n, p in sig.parameters.items() if n not in ("self", "cls") and p.kind not in skip]


def _documented(obj, is_class: bool) -> set[str]:
    doc = (docscrape.ClassDoc(obj, config={"show_class_members": False}) if is_class
           else docscrape.FunctionDoc(obj))
    sections = doc["Parameters"] + (doc["Attributes"] if is_class else [])
    names: set[str] = set()
    for item in sections:
        for n in item.name.split(","):
            names.add(n.strip().lstrip("*"))
    return names


def _objects():
    for mod_name in _public_modules():
        mod = importlib.import_module(mod_name)
        for name in sorted(vars(mod)):
            obj = getattr(mod, name)
            if name.startswith("_") or getattr(obj, "__module__", None) != mod_name:
                continue
            if inspect.isfunction(obj):
                yield f"{mod_name}.{name}", obj, False
            elif inspect.isclass(obj):
                yield f"{mod_name}.{name}", obj, True
                for meth, fn in sorted(vars(obj).items()):
                    if meth.startswith("_"):
                        continue
                    if isinstance(fn, (staticmethod, classmethod)):
                        fn = fn.__func__
                    if inspect.isfunction(fn):
                        yield f"{mod_name}.{name}.{meth}", fn, False


def _violations() -> dict[str, list[str]]:
    out = {}
    for qual, obj, is_class in _objects():
        target = obj.__init__ if is_class else obj
        if is_class and target is object.__init__:
            continue
        params = _params(target)
        if not params:
            continue
        try:
            documented = _documented(obj, is_class)
        except Exception as exc:  # noqa: BLE001 - a docstring numpydoc cannot parse is a violation
            out[qual] = [f"unparsable docstring: {exc}"]
            continue
        missing = [p for p in params if p not in documented]
        if missing:
            out[qual] = missing
    return out


def _debt() -> set[str]:
    lines = DEBT_FILE.read_text().splitlines() if DEBT_FILE.exists() else []
    return {ln.strip() for ln in lines if ln.strip() and not ln.startswith("#")}


def test_public_callables_document_every_parameter() -> None:
    bad = _violations()
    debt = _debt()
    new = {q: m for q, m in bad.items() if q not in debt}
    assert not new, "undocumented parameters (add a numpydoc Parameters section):\n" + "\n".join(
        f"  {q}: {', '.join(m)}" for q, m in sorted(new.items()))
    fixed = sorted(debt - set(bad))
    assert not fixed, ("these are documented now; delete their lines from "
                       f"{DEBT_FILE.name}:\n  " + "\n  ".join(fixed))


def test_the_checker_catches_a_missing_parameter() -> None:
    def documented(a: int, b: int) -> int:
        """Add.

        Parameters
        ----------
        a : int
            First.
        b : int
            Second.

        Returns
        -------
        int
            The sum.
        """
        return a + b

    def undocumented(a: int, b: int) -> int:
        """Add.

        Parameters
        ----------
        a : int
            First.
        """
        return a + b

    assert _params(documented) == ["a", "b"]
    assert _documented(documented, False) == {"a", "b"}
    assert set(_params(undocumented)) - _documented(undocumented, False) == {"b"}
