import sys

from firmware_sim.server import main

sys.exit(main())
