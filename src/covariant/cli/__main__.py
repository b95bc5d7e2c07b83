"""``python -m covariant.cli``."""

import sys

from covariant.cli import main

sys.exit(main())
