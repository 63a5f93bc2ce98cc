"""``python -m vihe.cli``: the ``vihe`` command (what ``torchrun -m vihe.cli`` runs, too)."""

import sys

from vihe.cli import main

sys.exit(main())
