"""`python -m changedet.cli ...` = the `changedet` command."""

from changedet.cli import main

main()
