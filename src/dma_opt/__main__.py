"""``python -m dma_opt`` runs the ``dma-opt`` command line."""

from dma_opt.cli import main

raise SystemExit(main())
