"""``python -m pyramid_warp`` runs the ``pyramid-warp`` command."""

import sys

from .cli import main

sys.exit(main())
