#!/usr/bin/env python3
"""Start one magicmap agent process per host config and stop them all on Ctrl-C.

    python deploy/launch.py deploy/small/*.toml --sim-start-delay 5 [--logs runs/logs]

Each agent is a separate process (``magicmap agent --config FILE``) talking to the others only
over Zenoh, as on separate hosts. ``--sim-start-delay S`` gives configs with a simulated clock a
common time zero S wall seconds from now (every process reads the same simulated time). See
docs/agent.md.
"""

import sys

from agent.demo.launcher import main

if __name__ == "__main__":
    sys.exit(main())
