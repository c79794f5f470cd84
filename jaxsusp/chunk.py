"""The chunk loop: advance to a strain with any step function (it knows no physics).

A step function ``step(state, p, strain_end, acc) -> (state, acc, StepReport)``
takes one step (explicit or implicit Euler) or one sub-chunk (the adaptive
integrator) towards ``strain_end``, adds what it covered to the
:class:`jaxsusp.observables.Accumulator` and reports its diagnostics;
:func:`advance_to` repeats it under ``jax.lax.while_loop`` until the strain is
reached (in the direction of shear) and folds the reports into one
:class:`jaxsusp.state.ChunkStats`.
"""
from __future__ import annotations

from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp

from .observables import Accumulator
from .state import ChunkStats

__all__ = ["StepReport", "advance_to"]


class StepReport(NamedTuple):
    """Diagnostics of one call of a step function (every field a () array).

    steps: time steps taken (1 for a fixed-step scheme); rejected: steps
    solved again; iterations, residual, converged, min_gap_over_hr: of the
    (last) velocity solve; finite: the new state and its eta are finite.
    """

    steps: jax.Array
    rejected: jax.Array
    iterations: jax.Array
    residual: jax.Array
    converged: jax.Array
    min_gap_over_hr: jax.Array
    finite: jax.Array


def advance_to(step: Callable, state, p, strain_end, *, direction, max_calls: int, direct_as_flag: bool = False):
    """Repeat ``step`` until ``state.strain`` reaches ``strain_end``.

    Args:
      step: the step function (module docstring).
      direction: () +1 for forward shear, -1 for reversed (traced).
      max_calls: cap on step calls (the loop stops there; ChunkStats.steps says so).
      direct_as_flag: report dense fallbacks as 0/1 (the adaptive integrator
        integrates its stage evaluations, so their count is not meaningful).
    Returns:
      (state, ChunkStats).
    """

    def cond(c):
        st, k, *_ = c
        return (direction * (strain_end - st.strain) > 1e-12) & (k < max_calls)

    def body(c):
        st, k, acc, tot, iterations = c
        st, acc, r = step(st, p, strain_end, acc)
        tot = StepReport(
            tot.steps + r.steps,
            tot.rejected + r.rejected,
            jnp.maximum(tot.iterations, r.iterations),
            jnp.maximum(tot.residual, r.residual),
            tot.converged & r.converged,
            jnp.minimum(tot.min_gap_over_hr, r.min_gap_over_hr),
            tot.finite & r.finite,
        )
        return st, k + 1, acc, tot, iterations + r.iterations

    zi = jnp.zeros((), jnp.int32)
    start = StepReport(zi, zi, zi, jnp.zeros(()), jnp.ones((), bool), jnp.asarray(jnp.inf), jnp.ones((), bool))
    st, _, acc, tot, iterations = jax.lax.while_loop(cond, body, (state, zi, Accumulator.zero(), start, zi))
    overflow = (st.nbrs.did_buffer_overflow != 0) | (acc.overflow > 0)
    direct = (acc.direct > 0) if direct_as_flag else acc.direct
    return st, ChunkStats(acc.means(), tot.steps, tot.rejected, tot.iterations, tot.residual, tot.converged,
                          tot.min_gap_over_hr, overflow, tot.finite, direct.astype(jnp.int32), iterations)
