"""Suite-wide setup: the table disk cache goes to a temporary folder, not the user's cache.

Every pytest process (each xdist worker) gets its own folder unless ``DMA_OPT_CACHE_DIR`` is
already set, so a test run neither reads tables left by an older version of the code in the
user's cache nor leaves files there.
"""

from __future__ import annotations

import os
import tempfile


def pytest_configure(config) -> None:
    if "DMA_OPT_CACHE_DIR" not in os.environ:
        os.environ["DMA_OPT_CACHE_DIR"] = tempfile.mkdtemp(prefix="dma_opt_test_cache_")
    # the MPC's tail tables (30 MB each) stay in memory: every worker's folder starts empty, so
    # the disk would only take writes, beside the real-time emulator tests; the tests of that
    # cache (tests/control/mpc/test_tail_cache.py) turn it on themselves
    os.environ.setdefault("DMA_OPT_TAIL_CACHE_MB", "0")
