"""``python -m dgfusion`` (and ``torchrun -m dgfusion``) is the command line."""

import sys

from dgfusion.cli import main

if __name__ == "__main__":
    sys.exit(main())
