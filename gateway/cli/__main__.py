"""``python -m gateway.cli``: the ``uwb-gateway`` command."""

import sys

from gateway.cli import main

sys.exit(main())
