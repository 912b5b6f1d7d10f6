"""``python -m visform ...``: the same command line as the ``visform`` console script."""

from visform.cli import main

main()
