"""``python -m sarmesh`` is the ``sarmesh`` command."""

from sarmesh.cli import main

raise SystemExit(main())
