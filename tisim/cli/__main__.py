"""``python -m tisim.cli``: the command line."""

from . import main

main()
