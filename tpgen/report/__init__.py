"""Report stage: the published figures (:mod:`tpgen.report.plots`), the
self-contained HTML report of a design and its emitted module (:mod:`tpgen.report.report`)
and what the commands print (:mod:`tpgen.report.summary`).

matplotlib is the optional extra ``tpgen[plot]``, imported only when a figure is drawn.
"""
