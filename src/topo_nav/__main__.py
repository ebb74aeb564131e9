"""``python -m topo_nav``: the `topo-nav` command."""

import sys

from topo_nav.cli import main

sys.exit(main())
