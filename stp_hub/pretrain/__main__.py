"""``python -m stp_hub.pretrain``: the ``stp-pretrain`` command line."""

import sys

from .cli import main

if __name__ == "__main__":
    sys.exit(main())
