"""`python -m swarm ...` is the `swarm` command."""

from swarm.commands.cli import main

raise SystemExit(main())
