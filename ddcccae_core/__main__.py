"""``python -m ddcccae_core <command>``: see :mod:`ddcccae_core.cli`."""

import sys

try:
    from .cli import main

    status = main()
except KeyboardInterrupt:  # Ctrl-C while the modules were still being imported
    print("interrupted", file=sys.stderr)
    status = 130
sys.exit(status)
