"""``python -m cellctl``: the same as the ``cellctl`` console script."""

import sys

from cellctl.cli import main

sys.exit(main())
