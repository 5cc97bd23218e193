"""`python -m autopilot` is the `autopilot` command."""

from autopilot.cli import main

raise SystemExit(main())
