import sys

from nmpc_testbed.cli import main

sys.exit(main())
