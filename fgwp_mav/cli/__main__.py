"""`python -m fgwp_mav.cli`."""

import sys

from . import main

sys.exit(main())
