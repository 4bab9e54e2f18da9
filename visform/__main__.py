"""`python -m visform` is the `visform` command."""

import sys

from visform.apps.cli import main

sys.exit(main())
