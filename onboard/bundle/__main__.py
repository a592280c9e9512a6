import sys

from onboard.bundle.cli import main

sys.exit(main())
