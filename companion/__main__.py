"""``python -m companion``: the per-vehicle companion process."""

from companion.cli import main

raise SystemExit(main())
