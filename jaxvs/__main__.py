"""``python -m jaxvs`` is the ``jaxvs`` command."""

import sys

from .cli.paper import main

sys.exit(main())
