"""Layer 7, the face: the ``servofunnel`` command line.

:mod:`~servofunnel.cli.main` parses arguments and dispatches; :mod:`~servofunnel.cli.rt` and
:mod:`~servofunnel.cli.studies` add the real-time and study commands. Each command calls one
application function and maps every user error to one line on stderr and exit status 2.

May import: everything.
"""

from servofunnel.cli.main import main

__all__ = ["main"]
