"""Make the independent oracles importable as ``dma_opt_tests_model_oracles``.

``tests/model`` has no ``__init__.py``; the oracle module is loaded by path under a unique name so
that it cannot clash with a helper of the same basename in another test folder.
"""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

_NAME = "dma_opt_tests_model_oracles"

if _NAME not in sys.modules:
    _spec = importlib.util.spec_from_file_location(_NAME, Path(__file__).with_name("oracles.py"))
    _mod = importlib.util.module_from_spec(_spec)
    sys.modules[_NAME] = _mod  # dataclasses look their module up while the class is created
    _spec.loader.exec_module(_mod)
