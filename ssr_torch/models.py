"""Registry of nonlinear models f(x, u; θ) that a config can pick by name (``system.model``).

A model is a vectorised function ``f(x, u, theta, **params) -> x⁺ mean`` with x [..., n],
u [..., m], θ [..., k] broadcast over leading dimensions. Write it with ``+ - * / **``,
indexing and the functions of :mod:`ssr_torch.intervals` (``I.stack``, ``I.sin``, …) so that the
same code also runs on interval tensors: that is how the package bounds γ and the Jacobian over
boxes soundly (DESIGN §3). Register it once::

    from ssr_torch import intervals as I
    from ssr_torch.models import register_model

    @register_model("pendulum", state_dim=2, input_dim=1, param_dim=1)
    def pendulum(x, u, theta, tau=0.05):
        x1, x2 = x[..., 0], x[..., 1]
        return I.stack([x1 + tau * x2, x2 + tau * (-theta[..., 0] * I.sin(x1) + u[..., 0])], dim=-1)

and run ``ssr-synth system=vanderpol system.module=my_package.models system.model=pendulum ...``
(``system.module`` is imported first so that its decorators run).

A model that is linear in θ, f(x, u; θ) = f0(x, u) + G(x, u) θ, may declare it with
``theta_linear=(f0, G)``: f0(x, u, **params) → [..., n] and G(x, u, **params) → [..., n, k]
(plain tensors suffice). That is what :mod:`ssr_torch.learn` needs to estimate θ from data by
least squares (DESIGN §11).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Dict, Optional, Tuple

from . import intervals as I
from .errors import InputError

__all__ = ["ModelSpec", "register_model", "get_model", "name_of", "available_models", "vanderpol"]


@dataclass(frozen=True)
class ModelSpec:
    """A registered model and its dimensions (state n, input m, parameter k); ``theta_linear``
    is (f0, G) when the model declares f = f0(x, u) + G(x, u) θ (else None)."""

    name: str
    fn: Callable
    state_dim: int
    input_dim: int
    param_dim: int
    theta_linear: Optional[Tuple[Callable, Callable]] = None


_MODELS: Dict[str, ModelSpec] = {}


def register_model(name: str, *, state_dim: int, input_dim: int, param_dim: int,
                   theta_linear: Optional[Tuple[Callable, Callable]] = None):
    """Decorator: register ``fn`` under ``name`` with its dimensions ``state_dim`` (n),
    ``input_dim`` (m) and ``param_dim`` (k); ``theta_linear``: its (f0, G) when f is linear in
    θ (module docstring), else None."""

    def deco(fn: Callable) -> Callable:
        _MODELS[name] = ModelSpec(name, fn, int(state_dim), int(input_dim), int(param_dim),
                                  theta_linear)
        return fn

    return deco


def get_model(name: str) -> ModelSpec:
    if name not in _MODELS:
        raise InputError("system.model", f"unknown model {name!r}; registered: {available_models()} "
                         "(set system.module to import yours)")
    return _MODELS[name]


def name_of(fn: Callable):
    """The registered name of a model function, or None."""
    for spec in _MODELS.values():
        if spec.fn is fn:
            return spec.name
    return None


def available_models() -> list:
    return sorted(_MODELS)


def _vanderpol_f0(x, u, tau: float = 0.1):
    """Van der Pol's θ-free part f0 = [x1 + τx2, x2 − τx1 + u], [..., 2]."""
    x1, x2 = x[..., 0], x[..., 1]
    return I.stack([x1 + tau * x2, x2 - x1 * tau + u[..., 0]], dim=-1)


def _vanderpol_G(x, u, tau: float = 0.1):
    """Van der Pol's ∂f/∂θ = [0, τ(1 − x1²)x2]ᵀ, [..., 2, 1]."""
    x1, x2 = x[..., 0], x[..., 1]
    return I.stack([0 * x1, tau * (1 - x1 ** 2) * x2], dim=-1)[..., None]


@register_model("vanderpol", state_dim=2, input_dim=1, param_dim=1,
                theta_linear=(_vanderpol_f0, _vanderpol_G))
def vanderpol(x, u, theta, tau: float = 0.1):
    """Discrete-time Van der Pol oscillator (paper Sec. V-B):

        x1⁺ = x1 + τ x2,   x2⁺ = x2 + (−x1 + θ(1 − x1²) x2) τ + u.
    """
    x1, x2 = x[..., 0], x[..., 1]
    return I.stack([x1 + tau * x2,
                    x2 + (-x1 + theta[..., 0] * (1 - x1 ** 2) * x2) * tau + u[..., 0]], dim=-1)


def _linear2_f0(x, u, a: float = 0.9, b: float = 0.7):
    return a * x + b * u


def _linear2_G(x, u, a: float = 0.9, b: float = 0.7):
    import torch

    return torch.eye(2, dtype=x.dtype).expand(*x.shape[:-1], 2, 2)


@register_model("linear2", state_dim=2, input_dim=2, param_dim=2,
                theta_linear=(_linear2_f0, _linear2_G))
def linear2(x, u, theta, a: float = 0.9, b: float = 0.7):
    """x⁺ = a·x + b·u + θ in 2-D: the linear case study written as a nonlinear model."""
    return I.stack([a * x[..., 0] + b * u[..., 0] + theta[..., 0],
                    a * x[..., 1] + b * u[..., 1] + theta[..., 1]], dim=-1)


# ARCH-COMP benchmark models (issue 12; conf/system/anaesthesia.yaml). Appended: keep at the end.

#: anaesthesia delivery (ARCH-COMP 2019 stochastic category, 3-D): x⁺ = A x + B u + w
ANAESTHESIA_A = ((0.8192, 0.03412, 0.01265), (0.01646, 0.9822, 0.0001), (0.0009, 0.00002, 0.9989))
ANAESTHESIA_B = (0.01883, 0.0002, 0.00001)


@register_model("anaesthesia", state_dim=3, input_dim=1, param_dim=1)
def anaesthesia(x, u, theta):
    """Anaesthesia delivery with an uncertain pump gain θ: x⁺ = A x + θ·B u (ARCH-COMP 2019).

    θ multiplies the infused propofol rate u; θ = 1 is the published model. Written row by row
    with + and * so that it runs on intervals (certified δ1 and Jacobian bounds, DESIGN §3).
    Shapes: x [..., 3], u [..., 1], θ [..., 1] → [..., 3].
    """
    x0, x1, x2 = x[..., 0], x[..., 1], x[..., 2]
    tu = theta[..., 0] * u[..., 0]
    A, B = ANAESTHESIA_A, ANAESTHESIA_B
    return I.stack([A[i][0] * x0 + A[i][1] * x1 + A[i][2] * x2 + B[i] * tu for i in range(3)],
                   dim=-1)


def _patrol_robot_f0(x, u):
    """The patrol robot's θ-free part f0 = x, [..., 2]."""
    return x


def _patrol_robot_G(x, u):
    """The patrol robot's ∂f/∂θ = u1 (cos u2, sin u2)ᵀ, [..., 2, 1]."""
    return I.stack([u[..., 0] * I.cos(u[..., 1]), u[..., 0] * I.sin(u[..., 1])], dim=-1)[..., None]


@register_model("patrol_robot", state_dim=2, input_dim=2, param_dim=1,
                theta_linear=(_patrol_robot_f0, _patrol_robot_G))
def patrol_robot(x, u, theta):
    """The patrol robot of ARCH-COMP's 2025 scripts (ArchCompStochasticModels.jl,
    ``reduced_patrol_robot``), its control strength θ unknown:

        x⁺ = x + θ u1 (cos u2, sin u2),   u ∈ [−1, 1]²  (u1 a speed, u2 a heading in radians),

    θ = 10 is the published model. The input enters nonlinearly, so the interval arithmetic of
    the model bounds it per input box as well as per cell (DESIGN §3).
    Shapes: x [..., 2], u [..., 2], θ [..., 1] → [..., 2].
    """
    step = theta[..., 0] * u[..., 0]
    return I.stack([x[..., 0] + step * I.cos(u[..., 1]), x[..., 1] + step * I.sin(u[..., 1])],
                   dim=-1)
