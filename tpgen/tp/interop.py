"""TP transform stage: the vertex systems and the TP model as python-control systems.

A TP model's vertices are system matrices S_r = [A_r B_r] (the servo: n = 3 state
rows) or, when :func:`tpgen.tp.transform.transform` sampled state-space systems,
[[A_r, B_r], [C_r, D_r]] with ``TPModel.states`` = n. This module turns them back into
systems of the python-control library (the optional extra ``[control]``):

* :func:`vertex_systems`: one ``StateSpace`` per vertex (flattened in the order of the
  vertex tensor's index, as everywhere in tpgen);
* :func:`tp_system`: the TP approximation S_TP(p) at one parameter point;
* :func:`closed_loop_vertex_systems`: A_r − B_r K_r per vertex of a designed servo.

An [A B] model gets the full state as output (C = I, D = 0). ``dt`` makes discrete-time
systems of the same matrices (python-control's convention: ``dt=True`` unspecified,
a number the sample time); no discretisation is done here.

For a designed servo ``d`` (:func:`tpgen.pipeline.design_servo`),
``closed_loop_vertex_systems(d.model, d.ctrl)`` gives the vertex loops whose poles
``tpgen design`` prints.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from ..errors import TargetToolError
from .transform import TPModel

__all__ = ["vertex_systems", "tp_system", "closed_loop_vertex_systems", "split_system"]


def _control() -> Any:
    try:
        import control
    except ImportError:
        raise TargetToolError("python-control not installed: pip install tpgen[control] "
                              "(or pip install control)") from None
    return control


def split_system(S: np.ndarray, states: int | None = None
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The matrices (A, B, C, D) of a system matrix.

    Parameters
    ----------
    S : ndarray, shape (rows, cols)
        [[A, B], [C, D]] with ``states`` = n rows of A, or [A B] (``states`` None or
        the row count), which gets the full state as output: C = I, D = 0.
    states : int, optional
        The number n of states.

    Returns
    -------
    A, B, C, D : ndarray

    Raises
    ------
    ValueError
        ``states`` does not fit the matrix (not in [1, rows], or no input column).

    Examples
    --------
    >>> import numpy as np
    >>> A, B, C, D = split_system(np.array([[0.0, 1.0, 0.0], [-2.0, -3.0, 1.0]]))
    >>> A.shape, B.ravel(), C, D.ravel()
    ((2, 2), array([0., 1.]), array([[1., 0.],
           [0., 1.]]), array([0., 0.]))
    >>> S = np.array([[0.0, 1.0, 0.0], [-2.0, -3.0, 1.0], [1.0, 0.0, 0.0]])
    >>> split_system(S, states=2)[2]                   # C of a position output
    array([[1., 0.]])
    """
    S = np.asarray(S, dtype=float)
    rows, cols = S.shape
    n = rows if states is None else int(states)
    if not 0 < n <= rows or n >= cols:
        raise ValueError(f"states = {n} does not fit a {rows} x {cols} system matrix")
    A, B = S[:n, :n], S[:n, n:]
    if n == rows:
        return A, B, np.eye(n), np.zeros((n, cols - n))
    return A, B, S[n:, :n], S[n:, n:]


def _ss(S: np.ndarray, states: int | None, dt: float | bool | None) -> Any:
    control = _control()
    A, B, C, D = split_system(S, states)
    return control.ss(A, B, C, D) if dt is None else control.ss(A, B, C, D, dt)


def vertex_systems(model: TPModel, *, dt: float | bool | None = None) -> list:
    """The vertex systems of a TP model as python-control ``StateSpace`` objects.

    Parameters
    ----------
    model : TPModel
    dt : float or True, optional
        Makes discrete-time systems of the same matrices (python-control's ``dt``).

    Returns
    -------
    list of control.StateSpace
        In the flattened order of ``model.vertices``.

    Raises
    ------
    TargetToolError
        python-control is not installed (one line: how to install it).

    Examples
    --------
    >>> import numpy as np
    >>> from tpgen.tp.transform import transform
    >>> def S(p):                            # [A(p) B], A = [[0, 1], [-1 - p^2, -1]]
    ...     return np.array([[0.0, 1.0, 0.0], [-1.0 - p[0] ** 2, -1.0, 1.0]])
    >>> m = transform(S, [(-1.0, 1.0)], 11)
    >>> [(s.nstates, s.ninputs, s.noutputs) for s in vertex_systems(m)]
    [(2, 1, 2), (2, 1, 2)]
    >>> [float(s.A[1, 0].round(6)) for s in vertex_systems(m, dt=0.01)]
    [-2.0, -1.0]
    """
    flat = model.vertices.reshape((-1,) + model.vertices.shape[-2:])
    return [_ss(V, model.states, dt) for V in flat]


def tp_system(model: TPModel, p: ArrayLike, *, dt: float | bool | None = None) -> Any:
    """The TP model at one parameter point as a python-control ``StateSpace``.

    Parameters
    ----------
    model : TPModel
    p : array_like, shape (N,)
    dt : float or True, optional
        As :func:`vertex_systems`.

    Returns
    -------
    control.StateSpace
        The system of :math:`S_{TP}(p) = \\sum_r w_r(p) S_r`.

    Examples
    --------
    >>> import numpy as np
    >>> from tpgen.tp.transform import transform
    >>> def S(p):
    ...     return np.array([[0.0, 1.0, 0.0], [-1.0 - p[0] ** 2, -1.0, 1.0]])
    >>> m = transform(S, [(-1.0, 1.0)], 11)
    >>> tp_system(m, [0.5]).A.round(6) + 0.0         # the grid has 0.4 and 0.6
    array([[ 0.  ,  1.  ],
           [-1.26, -1.  ]])
    """
    return _ss(model.evaluate(p), model.states, dt)


def closed_loop_vertex_systems(model: TPModel, ctrl: Any, *,
                               dt: float | bool | None = None) -> list:
    """Per vertex r the closed loop of its own gain as a python-control ``StateSpace``.

    Parameters
    ----------
    model : TPModel
    ctrl : object
        Its ``gains`` (I_1, ..., I_N, inputs, n): one state-feedback gain K_r per vertex
        (a :class:`tpgen.control.design.TPController`).
    dt : float or True, optional
        As :func:`vertex_systems`.

    Returns
    -------
    list of control.StateSpace
        ẋ = (A_r − B_r K_r) x, full-state output, no input: their poles are the vertex
        poles ``tpgen design`` prints.

    Examples
    --------
    >>> import numpy as np
    >>> from types import SimpleNamespace
    >>> from tpgen.tp.transform import transform
    >>> def S(p):
    ...     return np.array([[0.0, 1.0, 0.0], [-1.0 - p[0] ** 2, -1.0, 1.0]])
    >>> m = transform(S, [(-1.0, 1.0)], 11)             # A_r[1, 0] = -2, -1
    >>> ctrl = SimpleNamespace(gains=np.array([[[0.0, 2.0]], [[1.0, 2.0]]]))
    >>> loops = closed_loop_vertex_systems(m, ctrl)
    >>> [np.sort(s.poles().real).round(6).tolist() for s in loops]
    [[-2.0, -1.0], [-2.0, -1.0]]
    """
    control = _control()
    flat_v = model.vertices.reshape((-1,) + model.vertices.shape[-2:])
    flat_k = np.asarray(ctrl.gains).reshape((-1,) + np.asarray(ctrl.gains).shape[-2:])
    out = []
    for V, K in zip(flat_v, flat_k):
        A, B, _, _ = split_system(V, model.states)
        Acl = A - B @ K
        n = A.shape[0]
        args = (Acl, np.zeros((n, 0)), np.eye(n), np.zeros((n, 0)))
        out.append(control.ss(*args) if dt is None else control.ss(*args, dt))
    return out
