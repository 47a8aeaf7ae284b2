"""``python -m harness.bench``: the benchmark suite without the rest of the CLI."""

from harness.bench.cli import main

raise SystemExit(main())
