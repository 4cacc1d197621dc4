"""`python -m vrhcf_core.cli`: the `vrhcf` command."""
import sys

from vrhcf_core.cli.main import main

sys.exit(main())
