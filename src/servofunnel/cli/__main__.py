"""``python -m servofunnel.cli`` runs the command line."""

from servofunnel.cli.main import main

raise SystemExit(main())
