"""``python -m evvpr`` runs the CLI."""

import sys

from evvpr.cli import main

sys.exit(main())
