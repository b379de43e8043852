"""``python -m services.cli``: the ``dreamctl`` command."""

from services.cli import main

raise SystemExit(main())
