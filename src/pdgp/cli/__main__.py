"""`python -m pdgp.cli`: the `pdgp` command."""

import sys

from pdgp.cli import main

sys.exit(main())
