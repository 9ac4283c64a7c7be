"""``python -m ocusim``: the same as the ``ocusim`` command."""

import sys

from ocusim.cli import main

sys.exit(main())
