"""Suite-wide setup: the table disk cache goes to a temporary folder, not the user's cache.

Every pytest process (each xdist worker) gets its own folder unless ``DMA_OPT_CACHE_DIR`` is
already set, so a test run neither reads tables left by an older version of the code in the
user's cache nor leaves files there.

Ctrl-C: a suite started in the background of a non-interactive shell (``make test &`` in a
script, ``nohup``) inherits SIGINT ignored, and Python then installs no KeyboardInterrupt
handler, in this process or in the commands the tests start (an ignored signal stays ignored
across exec).  The tests of Ctrl-C (interrupted solves, runs and imports) would fail for that
alone, so the suite takes Python's default handler back; a handled signal is reset to the
default in every child.
"""

from __future__ import annotations

import os
import signal
import tempfile


def pytest_configure(config) -> None:
    if signal.getsignal(signal.SIGINT) == signal.SIG_IGN:
        signal.signal(signal.SIGINT, signal.default_int_handler)
    if "DMA_OPT_CACHE_DIR" not in os.environ:
        os.environ["DMA_OPT_CACHE_DIR"] = tempfile.mkdtemp(prefix="dma_opt_test_cache_")
    # the MPC's tail tables (30 MB each) stay in memory: every worker's folder starts empty, so
    # the disk would only take writes, beside the real-time emulator tests; the tests of that
    # cache (tests/control/mpc/test_tail_cache.py) turn it on themselves
    os.environ.setdefault("DMA_OPT_TAIL_CACHE_MB", "0")
