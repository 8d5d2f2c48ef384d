"""Skip the tests that need SCIP (the ``miqp`` extra) when pyscipopt is not installed.

A test needs SCIP when its id names a SCIP backend, or a cvxpy backend with the quadratic cost
(cvxpy solves the MIQP with SCIP).  ``test_missing_scip_names_the_extra`` simulates the missing
package itself and always runs.
"""

from __future__ import annotations

import pytest

try:
    import pyscipopt  # noqa: F401

    HAVE_SCIP = True
except ImportError:
    HAVE_SCIP = False
REASON = "needs SCIP: pip install 'dma_opt[miqp]' (pyscipopt)"


def needs_scip(nodeid: str) -> bool:
    """Whether a test id exercises SCIP."""
    name = nodeid.lower()
    if "missing_scip" in name:
        return False
    return "scip" in name or ("cvxpy" in name and "quadratic" in name)


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    if HAVE_SCIP:
        return
    skip = pytest.mark.skip(reason=REASON)
    for item in items:
        if needs_scip(item.nodeid):
            item.add_marker(skip)
