"""``python -m jaxvs`` is the ``jaxvs`` command."""

import sys

from .cli import main

sys.exit(main())
