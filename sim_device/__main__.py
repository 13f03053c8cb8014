"""``python -m sim_device`` = the ``uwb-sim`` console script."""

from __future__ import annotations

import sys

from sim_device.cli import main

if __name__ == "__main__":
    sys.exit(main())
