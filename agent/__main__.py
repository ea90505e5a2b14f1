import os
import sys

from agent.process import main

code = main()
sys.stdout.flush()
sys.stderr.flush()
os._exit(code)  # at once: the session is closed and the log written; tearing the solvers down takes seconds
