"""``python -m torch_gpdm`` runs the ``torch-gpdm`` command line."""

import sys

from .app.cli import main

sys.exit(main())
