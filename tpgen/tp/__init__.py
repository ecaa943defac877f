"""TP transform stage: the TP model transformation of any LPV system.

Sampling on a grid, HOSVD and convex hulls turn an LPV system matrix function S(p) into a
TP (polytopic) model, :math:`S(p) \\approx \\sum \\prod_n w_{n,i_n}(p_n)\\,
S_{i_1 \\ldots i_N}` (eq. 11), with convex weighting functions. The library knows
nothing of servos: any callable S over a box of parameters will do.

* :func:`transform` → :class:`TPModel` (:mod:`tpgen.tp.transform`), on a
  :func:`uniform_grid` or a :func:`refined_grid`;
* the hull of one mode's basis, :func:`tpgen.tp.hull.hull`, of a kind in
  :data:`HULL_KINDS`;
* :func:`polytope_inclusion` → :class:`Inclusion`: does the polytope of the vertices
  contain S(p) itself (:mod:`tpgen.tp.inclusion`)?
* :func:`vertex_systems`, :func:`tp_system`, :func:`closed_loop_vertex_systems`: the
  vertices as python-control systems (:mod:`tpgen.tp.interop`, the ``[control]``
  extra).

Bad arguments raise :class:`~tpgen.errors.TransformError` (a
:class:`~tpgen.errors.HullError` from the hull), naming the argument.

Examples
--------
>>> import numpy as np
>>> from tpgen.tp import transform, polytope_inclusion
>>> def S(p):                                       # S(p) = [[p^2]] on [-1, 1]
...     return np.asarray(p, dtype=float)[..., :1, None] ** 2
>>> S.vectorized = True
>>> m = transform(S, [(-1.0, 1.0)], 21)
>>> m.vertices.ravel().round(6) + 0.0              # the hull [0, 1] of p^2
array([1., 0.])
>>> polytope_inclusion(S, m.vertices, m.domain).holds
True
"""

from __future__ import annotations

from .hull import HULL_KINDS
from .inclusion import Inclusion, hull_excess, inclusion_points, polytope_inclusion
from .interop import closed_loop_vertex_systems, split_system, tp_system, vertex_systems
from .transform import (TPModel, is_uniform, refined_grid, system_matrix, transform,
                        uniform_grid)

__all__ = ["transform", "TPModel", "uniform_grid", "refined_grid", "is_uniform",
           "system_matrix", "HULL_KINDS", "polytope_inclusion", "Inclusion",
           "hull_excess", "inclusion_points", "vertex_systems", "tp_system",
           "closed_loop_vertex_systems", "split_system"]
