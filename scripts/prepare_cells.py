#!/usr/bin/env python
"""Fill the shape and Γ caches of some cells before a sweep (see gwcnn_repro/cli/prepare.py).

    GWCNN_DATA=../shared/data python scripts/prepare_cells.py cell=modelnet10 profile=fast
"""

from gwcnn_repro.cli.prepare import main

if __name__ == "__main__":
    raise SystemExit(main())
