"""The `vrhcf` command line: `main` dispatches to one module per subcommand.

Each subcommand module (`simulate`, `eval`, `bench`, `train`) exposes `add_arguments(parser)` and
`run(args)`; the library code they call lives in the method modules and the eval/training wings.
"""
from vrhcf_core.cli.main import main

__all__ = ['main']
