"""Layer 6, the paper: its findings, the reproduction on the twin, figures, the report.

* :mod:`~servofunnel.paper.findings` - every checkable statement of the paper as a pure
  function of run results;
* :mod:`~servofunnel.paper.reproduce` - runs the paper's experiments and writes the
  reproduction (``servofunnel reproduce``);
* :mod:`~servofunnel.paper.figures` - the paper's figures;
* :mod:`~servofunnel.paper.report` - the comparison table and the self-contained HTML report.

May import: layers 1-5 and matplotlib.
"""
