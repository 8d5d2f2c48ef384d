"""``python -m dma_opt`` runs the ``dma-opt`` command line (signals handled from the start)."""

from dma_opt._entry import main

raise SystemExit(main())
