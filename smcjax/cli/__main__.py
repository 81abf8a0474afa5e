"""``python -m smcjax.cli``."""

import sys

from smcjax.cli.main import main

sys.exit(main())
