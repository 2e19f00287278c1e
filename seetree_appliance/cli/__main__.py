"""`python -m seetree_appliance.cli`: the same as the `seetree` command."""

import sys

from seetree_appliance.cli import main

sys.exit(main())
