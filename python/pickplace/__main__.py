"""`python -m pickplace generate ...` / `python -m pickplace eval ...` (README.md)."""

import sys

from .pickplace import main

sys.exit(main())
