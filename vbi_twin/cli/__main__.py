"""``python -m vbi_twin.cli``: the ``vbi-twin`` command."""

import sys

from vbi_twin.cli.app import main

sys.exit(main())
