"""``python -m onboard.runtime``: runs :func:`onboard.runtime.loop.main`."""

import sys

from onboard.runtime.loop import main

sys.exit(main())
