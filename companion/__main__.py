"""``python -m companion``: the per-vehicle companion process."""

from companion.app import main

raise SystemExit(main())
