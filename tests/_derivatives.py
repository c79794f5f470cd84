"""Shared check of forward-mode derivatives through simulation steps."""
import dataclasses

import jax
import jax.numpy as jnp


def eta_log_lc_derivative(sim, state, strain_end, h=1e-4):
    """d<eta>/d ln Lc over sim.advance(state -> strain_end): (jax.jvp, central difference with step h)."""

    def eta_of_log_lc(log_lc):
        _, cs = sim.advance(state, dataclasses.replace(sim.params, lc=jnp.exp(log_lc)), strain_end)
        return cs.mean["eta"]

    x0 = jnp.log(sim.params.lc)
    _, tangent = jax.jvp(eta_of_log_lc, (x0,), (jnp.ones_like(x0),))
    fd = (float(eta_of_log_lc(x0 + h)) - float(eta_of_log_lc(x0 - h))) / (2 * h)
    return float(tangent), fd
