"""``python -m bera.cli``: the ``bera`` command."""

import sys

from bera.cli import main

sys.exit(main())
