"""``python -m riftd`` is the same as the ``riftd`` console script."""

import sys

from riftd.cli.main import main

sys.exit(main())
