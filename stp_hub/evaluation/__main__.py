"""``python -m stp_hub.evaluation`` is ``stp-eval``."""

import sys

from .cli import main

sys.exit(main())
