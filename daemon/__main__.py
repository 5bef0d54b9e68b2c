"""Allow ``python -m daemon`` as an alias of the ``tankd`` command."""

from daemon.cli import main

raise SystemExit(main())
