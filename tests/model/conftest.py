"""Make the independent oracles importable as ``dma_opt_tests_model_oracles``, and the one bridge
from their raw units to a :class:`~dma_opt.model.Chain` as ``dma_opt_tests_model_helpers``.

``tests/model`` has no ``__init__.py``; the oracle module is loaded by path under a unique name so
that it cannot clash with a helper of the same basename in another test folder.  ``make_chain`` is
used inside hypothesis strategies (not only in tests), so it is a plain function, published as a
module under a unique name rather than as a fixture.
"""

from __future__ import annotations

import importlib.util
import sys
import types
from pathlib import Path

from dma_opt.model import Chain, UnitParams

_NAME = "dma_opt_tests_model_oracles"

if _NAME not in sys.modules:
    _spec = importlib.util.spec_from_file_location(_NAME, Path(__file__).with_name("oracles.py"))
    _mod = importlib.util.module_from_spec(_spec)
    sys.modules[_NAME] = _mod  # dataclasses look their module up while the class is created
    _spec.loader.exec_module(_mod)


def make_chain(raws: list) -> Chain:
    """The :class:`~dma_opt.model.Chain` of the oracle's raw units (``oracles.RawUnit``), in order."""
    return Chain(
        [
            UnitParams(
                n_motor_units=r.n,
                stiffness=r.k,
                rest_active=r.l_a,
                rest_inactive=r.l_o,
                holding_force=r.f_hold,
                failed=r.failed,
            )
            for r in raws
        ]
    )


_HELPERS = "dma_opt_tests_model_helpers"

if _HELPERS not in sys.modules:
    _helpers = types.ModuleType(_HELPERS, "make_chain for the model tests (see conftest.py).")
    _helpers.make_chain = make_chain
    sys.modules[_HELPERS] = _helpers
