"""Transition kernels of the gridded nominal model: one ``expect`` interface, several backends.

A kernel stands for P(j | x̃_n, ũ_u), the probability that x̃⁺ = Π(f0(x̃_n, ũ_u) + w̃) lands in
cell j (DESIGN §4, diagonal Σ):

    P(j | n, u) = ∏_d [Φ((b_{j,d} − m_d)/σ_d) − Φ((a_{j,d} − m_d)/σ_d)],  m = f0(x̃_n, ũ_u),

or, for a uniform noise w_d ~ U[−r_d, r_d] (:class:`AxisNoise`), the product of the overlaps
|[a_{j,d}, b_{j,d}] ∩ [m_d − r_d, m_d + r_d]| / (2r_d).

Mass that leaves the grid goes to the absorbing outside state, whose value is 0, so it simply
does not appear: ``expect`` returns a sub-stochastic expectation, which is sound for lower bounds.

Backends are picked by name from a registry (``make_kernel("exact", ...)``), like torchdiffeq's
solvers. Add one by subclassing :class:`Kernel` and decorating it with :func:`register`.
"""

from . import conv, dense, exact  # noqa: F401  (the backends register themselves)
from .base import (Kernel, AxisNoise, axis_noise, uniform_mass, register, make_kernel,
                   estimate_kernel, options_of, available, axis_factors, full_fp32,
                   unit_roundoff, gamma,
                   factor_error, compose_errors, AXIS_FACTOR_TEMPS,
                   axis_factor_temporaries, interval_mass, NDTR_ERROR_ULPS)

__all__ = ["Kernel", "AxisNoise", "axis_noise", "uniform_mass", "register", "make_kernel",
           "estimate_kernel", "options_of", "available", "axis_factors", "full_fp32",
           "unit_roundoff", "gamma", "factor_error", "compose_errors", "AXIS_FACTOR_TEMPS",
           "axis_factor_temporaries"]
