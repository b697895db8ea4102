"""``python -m nabrt``: the ``nabrt`` console script."""

from nabrt.services.cli import main

raise SystemExit(main())
