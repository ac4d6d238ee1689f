"""``python -m oia_lightning.cli``: the ``oia`` command."""

from oia_lightning.cli import main

main()
