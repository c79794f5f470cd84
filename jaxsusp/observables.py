"""Observables of one step, and their strain-weighted accumulation over a chunk.

Stress of the suspension (dimensionless: stresses over eta0 gammadot;
docs/physics.md "Stress"): Sigma = 2 eta0 E + (1/V) sum_p S_p (hydrodynamic
stresslets) + (1/V) sum_contacts r F_c (contact stress, split into its normal
and tangential parts), so eta = 1 + Sigma^p_12 / gammadot, N1 = Sigma_11 - Sigma_22,
N2 = Sigma_22 - Sigma_33 (over gammadot). Per-contact means (<mu>, plastic and
sliding fractions) are weighted by the number of contacts; <mu> pools the
contacts at the start and at the end of the step (a trapezoid rule).

:class:`Accumulator` is the pytree that a chunk carries: strain-weighted sums of
every observable (per-contact ones weighted by the contact count too), the
weights, and the overflow and dense-fallback counters.
"""
from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

from . import contact_forces as _cf
from .state import OBSERVABLES, PER_CONTACT

__all__ = ["stress_observables", "Accumulator"]


def stress_observables(geom, cf, cf_eff, stresslets, gammadot, p, *, volume: float, n_particles: int,
                       mu_end=None) -> dict:
    """Observables of one solved configuration (:data:`jaxsusp.state.OBSERVABLES`).

    Args:
      geom: PairGeometry of the K pairs in range; cf: ContactForces at the
        start of the step (None without contacts); cf_eff: the forces at the
        end of an implicit step, cut back onto the law (cf itself in an
        explicit evaluation; None without contacts).
      stresslets: (N, 3, 3) hydrodynamic stresslets of the solved flow.
      gammadot: () shear rate; p: Params.
      mu_end: None (an explicit evaluation: <mu> at the start), or (touching,
        mu) of the pairs at the end of an implicit step, (K,) each: the pairs
        with delta > 0 there (those that close within the step included) and
        mu at the law's load there.
    Returns:
      dict name -> () value.
    """
    sig_h = jnp.sum(stresslets, 0) / volume
    g = jnp.where(gammadot != 0, gammadot, 1.0)
    obs = {}
    obs["eta_hydro"] = 1.0 + sig_h[0, 1] / g
    obs["N1_hydro"] = (sig_h[0, 0] - sig_h[1, 1]) / g
    obs["N2_hydro"] = (sig_h[1, 1] - sig_h[2, 2]) / g
    if cf is not None:
        mom_n, mom_t, _ = _cf.contact_stress(geom, cf_eff)
        sig_cn, sig_ct = mom_n / volume, mom_t / volume
        sig_c = sig_cn + sig_ct
        closed = cf.closed
        n_c = jnp.sum(closed)
        n_c_safe = jnp.maximum(n_c, 1)
        mu_sum = jnp.sum(jnp.where(closed, cf.mu, 0.0))
        if mu_end is None:
            obs["mu_mean"] = mu_sum / n_c_safe
        else:
            # The trapezoid rule over the step: the contacts at its start and at its
            # end, pooled. A start-point rule is biased under a state-dependent step
            # (docs/numerics.md "Consistent implicit step").
            touching, mu_e = mu_end
            obs["mu_mean"] = (mu_sum + jnp.sum(jnp.where(touching, mu_e, 0.0))) / jnp.maximum(
                n_c + jnp.sum(touching), 1)
        obs["frac_plastic"] = jnp.sum(closed & (cf_eff.fn > p.lc)) / n_c_safe
        obs["contact_number"] = 2.0 * n_c / n_particles
        obs["sliding_fraction"] = jnp.sum(cf.sliding) / n_c_safe
    else:
        sig_cn = sig_ct = sig_c = jnp.zeros((3, 3))
        for key in ("mu_mean", "frac_plastic", "contact_number", "sliding_fraction"):
            obs[key] = jnp.zeros(())
    obs["eta_contact_normal"] = sig_cn[0, 1] / g
    obs["eta_contact_tangential"] = sig_ct[0, 1] / g
    obs["eta_contact"] = sig_c[0, 1] / g
    obs["N1_contact"] = (sig_c[0, 0] - sig_c[1, 1]) / g
    obs["N2_contact"] = (sig_c[1, 1] - sig_c[2, 2]) / g
    obs["eta"] = obs["eta_hydro"] + obs["eta_contact"]
    obs["N1"] = obs["N1_hydro"] + obs["N1_contact"]
    obs["N2"] = obs["N2_hydro"] + obs["N2_contact"]
    obs["gammadot"] = gammadot
    obs["reduced_shear_rate"] = 6 * jnp.pi * gammadot / p.lc
    obs["reduced_stress"] = obs["eta"] * obs["reduced_shear_rate"]
    return obs


@dataclasses.dataclass(frozen=True)
class Accumulator:
    """Strain-weighted sums over a chunk (a pytree; every leaf a () array).

    sums: dict name -> () sum of value x weight (OBSERVABLES);
    weight: () strain covered; contact_weight: () strain x contact count;
    overflow: () positive once any evaluation overflowed its pairs in range
      (not strain-weighted); direct: () dense-fallback solves.
    """

    sums: dict
    weight: jax.Array
    contact_weight: jax.Array
    overflow: jax.Array
    direct: jax.Array

    @classmethod
    def zero(cls) -> "Accumulator":
        z = lambda: jnp.zeros(())  # noqa: E731
        return cls({k: z() for k in OBSERVABLES}, z(), z(), z(), z())

    def add(self, ev, dg) -> "Accumulator":
        """Add one evaluation ``ev`` (jaxsusp.state.Evaluation) over strain ``dg``."""
        n_c = ev.info["n_contacts"].astype(float)
        sums = {key: self.sums[key] + ev.obs[key] * (dg * n_c if key in PER_CONTACT else dg) for key in OBSERVABLES}
        return Accumulator(
            sums,
            self.weight + dg,
            self.contact_weight + dg * n_c,
            self.overflow + ev.info["range_overflow"].astype(dg.dtype),
            self.direct + ev.info["direct_solves"].astype(dg.dtype),
        )

    def means(self) -> dict:
        """dict name -> strain-weighted mean (per-contact ones over the contacts)."""
        w = jnp.where(self.weight > 0, self.weight, 1.0)
        wc = jnp.where(self.contact_weight > 0, self.contact_weight, 1.0)
        return {key: self.sums[key] / (wc if key in PER_CONTACT else w) for key in OBSERVABLES}


jax.tree_util.register_dataclass(
    Accumulator, data_fields=["sums", "weight", "contact_weight", "overflow", "direct"], meta_fields=[])
