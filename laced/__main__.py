"""``python -m laced``: the same as the ``laced`` command."""

from laced.cli import main

main()
