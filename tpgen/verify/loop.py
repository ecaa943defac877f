"""Verify stage: the sampled closed-loop driver shared by SIL and PIL (and HIL next).

Each sample k: record x_k, quantise it to the controller's input words, ask the
controller for its output word (``step(words) -> u``: the compiled C module, a target
over a link, …), apply u = word · 2^−frac_bits to the plant for one sample
(``advance(x, u) -> x``). The run stops at the first non-finite state, as the compiled
C loop driver (``templates/sil_loop.c.j2``) does.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable, Sequence

import numpy as np

__all__ = ["LoopRun", "closed_loop"]


@dataclass
class LoopRun:
    """A driven closed loop.

    Attributes
    ----------
    x : ndarray (steps + 1, nx)
        States at the samples (rows after a non-finite state are NaN).
    x_words : ndarray (samples, nx), int64
        The controller's input words.
    u_words : ndarray (samples,), int64
        Its output words.
    samples : int
        Samples run: ``steps``, or the index of the first non-finite state.
    """

    x: np.ndarray
    x_words: np.ndarray
    u_words: np.ndarray
    samples: int


def closed_loop(step: Callable[[Sequence[int]], int],
                advance: Callable[[tuple, float], tuple],
                quantize: Callable[[tuple], Sequence[int]], x0: Sequence[float],
                steps: int, u_scale: float, *,
                progress: Callable[[int, int], None] | None = None,
                progress_every: int = 2000) -> LoopRun:
    """Run ``steps`` samples of a sampled closed loop (see the module docstring).

    Parameters
    ----------
    step : callable
        ``step(words) -> u_word``: the controller under test.
    advance : callable
        ``advance(x, u) -> x``: the plant over one sample with u held.
    quantize : callable
        ``quantize(x) -> words``: the controller's input quantiser.
    x0 : sequence of float
    steps : int
    u_scale : float
        Volts per output word (2^−frac_bits of u).
    progress : callable, optional
        ``progress(done, total)``, every ``progress_every`` samples and at the end.
    """
    nx = len(x0)
    X = np.full((steps + 1, nx), np.nan)
    XW = np.empty((steps, nx), dtype=np.int64)
    UW = np.empty(steps, dtype=np.int64)
    x = tuple(float(v) for v in x0)
    isfinite = math.isfinite
    for k in range(steps):
        X[k] = x
        if not all(isfinite(v) for v in x):
            return LoopRun(x=X, x_words=XW[:k], u_words=UW[:k], samples=k)
        w = quantize(x)
        uq = step(w)
        XW[k] = w
        UW[k] = uq
        x = advance(x, uq * u_scale)
        if progress is not None and k % progress_every == 0:
            progress(k, steps)
    X[steps] = x
    if progress is not None:
        progress(steps, steps)
    return LoopRun(x=X, x_words=XW, u_words=UW, samples=steps)
