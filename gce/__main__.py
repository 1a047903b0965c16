"""``python -m gce``: the same entry point as the ``gce`` console script."""

from __future__ import annotations

import sys

from gce.cli import main

if __name__ == "__main__":
    sys.exit(main())
