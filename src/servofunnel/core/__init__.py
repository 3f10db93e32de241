"""Layer 1, core numerics: models, references, controllers, feedforward. No I/O, no clock.

* :mod:`~servofunnel.core.kernels` - CasADi functions compiled to C and called by ctypes
  (content-hashed cache, CasADi-VM fallback);
* :mod:`~servofunnel.core.blocks` - the sample-block contract through which every component
  also exists as a symbolic one-sample update;
* :mod:`~servofunnel.core.model`, :mod:`~servofunnel.core.linear`,
  :mod:`~servofunnel.core.sympy_input`, :mod:`~servofunnel.core.normal_form` - the one
  symbolic model definition and what is derived from it;
* :mod:`~servofunnel.core.reference` - reference trajectories with exact derivatives;
* :mod:`~servofunnel.core.protocols` - the controller and feedforward protocols;
* :mod:`~servofunnel.core.controller` - the one base of every controller's Python path;
* :mod:`~servofunnel.core.twodof` - the two-degree-of-freedom combination;
* :mod:`~servofunnel.core.feedback` - funnel functions and funnel controllers;
* :mod:`~servofunnel.core.feedforward` - the servo-constraint solver and its tables;
* :mod:`~servofunnel.core.systems` - ready-made models.

May import: the standard library, numpy, scipy, casadi, sympy, and
:mod:`servofunnel.errors`.
"""
