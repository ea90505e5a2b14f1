import sys

from lab_sim.process import main

sys.exit(main())
