"""``python -m lowfc.cli``: the ``lowfc`` command."""

from . import main

main()
