"""``python -m priorkit.cli``: the same as the ``priorkit`` console script."""

from priorkit.cli import main

main()
