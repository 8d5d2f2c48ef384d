"""``python -m dma_opt`` runs the ``dma-opt`` command line."""

import sys

try:
    from dma_opt.cli import main
except KeyboardInterrupt:  # Ctrl-C before the command line could install its handlers
    print("dma-opt: interrupted by SIGINT; no output was written", file=sys.stderr)
    raise SystemExit(130) from None

raise SystemExit(main())
