"""``python -m ttlqg.cli``: the ``ttlqg`` command."""

from . import main

main()
