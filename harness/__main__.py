"""``python -m harness``: the ``rhc-harness`` command line."""

from harness.cli import main

raise SystemExit(main())
