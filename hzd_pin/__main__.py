"""``python -m hzd_pin`` is the ``hzd-pin`` command."""

import sys

from .cli import main

sys.exit(main())
