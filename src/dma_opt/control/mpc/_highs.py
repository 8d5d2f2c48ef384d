"""One way to create a HiGHS instance for every HiGHS user in :mod:`dma_opt.control.mpc`."""

from __future__ import annotations

import os
import sys
from typing import Any


def quiet_highs(output: bool = False) -> Any:
    """A ``highspy.Highs`` without its start-up banner on stdout (fd 1), logging per ``output``.

    The C++ library prints a banner when the first instance of a process is created; it would
    corrupt a ``--json`` output, so fd 1 is pointed at /dev/null for that moment.
    """
    import highspy  # a core dependency

    try:
        sys.stdout.flush()
        saved = os.dup(1)
    except (OSError, ValueError):  # no usable fd 1: just build it
        h = highspy.Highs()
        h.setOptionValue("output_flag", bool(output))
        return h
    devnull = os.open(os.devnull, os.O_WRONLY)
    try:
        os.dup2(devnull, 1)
        h = highspy.Highs()
        h.setOptionValue("output_flag", bool(output))
    finally:
        os.dup2(saved, 1)
        os.close(saved)
        os.close(devnull)
    return h
