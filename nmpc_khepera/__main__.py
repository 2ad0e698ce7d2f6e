"""``python -m nmpc_khepera`` is the ``nmpc-khepera`` command."""

from .cli import main

raise SystemExit(main())
