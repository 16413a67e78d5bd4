"""`python -m soundservo` is the `soundservo` command."""

from soundservo.cli.main import main

main()
