"""``python -m gse.cli``: the ``gse`` command."""

import sys

from gse.cli.commands import main

sys.exit(main())
