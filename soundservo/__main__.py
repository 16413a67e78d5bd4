"""`python -m soundservo` is the `soundservo` command."""

import gc

gc.disable()  # until the subcommand is loaded: see soundservo.cli.main.main

from soundservo.cli.main import main  # noqa: E402

main()
