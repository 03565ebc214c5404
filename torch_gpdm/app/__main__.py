"""``python -m torch_gpdm.app`` runs the ``torch-gpdm`` command line."""

import sys

from torch_gpdm.app.cli import main

sys.exit(main())
