"""Export controllers out of Python: standalone C99 source packages and FMUs.

* :func:`export_controller` -- a controller object to a C package (header, sources,
  Makefile, CMakeLists, example ``main.c``) that needs no CasADi or Python at run time;
* :class:`ExportedController` -- the compiled package behind the Python controller
  protocol (``reset``, ``step``, ``last``), for the real-time loop and for tests.
"""

from __future__ import annotations

from servofunnel.export.generate import export_controller, write_package
from servofunnel.export.spec import ExportError, controller_spec

__all__ = ["ExportError", "controller_spec", "export_controller", "write_package"]
