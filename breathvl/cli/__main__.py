"""``python -m breathvl.cli``: the ``breathvl`` command."""

import sys

from breathvl.cli import main

sys.exit(main())
