"""ssr_torch: correct-by-design control of parametric stochastic systems, in PyTorch.

The public API is listed here; everything else is private and may change.
"""

__version__ = "0.1.0"

from .errors import EXIT_INPUT, EXIT_INTERRUPTED, EXIT_REFUTED, InfeasibleError, InputError, SsrError
from .grid import Grid, input_levels
from .kernels import Kernel, make_kernel
from .imdp import ImdpSynthesis, synthesize_imdp
from .models import register_model
from .options import ImdpOptions, OpenLoopOptions, SolverOptions, SsrOptions
from .options import AbstractionOptions  # noqa: F401  the old name of SsrOptions (not in __all__)
from .pipeline import Abstraction, SynthesisResult, build_abstraction
from .problem import Problem
from .refinement import BestOfController, Controller, Trajectories, monte_carlo_check, simulate
from .reduction import FullOrderPlant, NoiseGain, ReducedController, ReducedOrder, reduce_for
from .certificates import (BestCertificate, Certificate, ImdpCertificate, OpenLoopCertificate,
                           RecurrenceCertificate, SsrCertificate)
from .methods import IMDP, SSR, Best, OpenLoop, Recurrence, Synthesis, synthesize
from .similarity import Stage2, compose, delta1_linear, stage2_linear, tv_gaussian
from .spec import DFA, Box, Polytope, formula_to_dfa, make_regions, parse
from .synthesis import ValueIterationResult, robust_value_iteration
from .systems import (GaussianNoise, LinearParametricSystem, NonlinearParametricSystem,
                      ParameterSet, UniformNoise)

# the app layer (ssr_torch.app) imports hydra: loaded on first use, so ``import ssr_torch``
# stays light; the library never imports it
_LAZY = {"compose_config": "app.config", "run": "app.runner",
         "abstraction_from_config": "app.builders", "problem_from_config": "app.builders",
         "certificate_from_config": "app.builders", "system_from_config": "app.builders",
         "uncertainty_from_config": "app.builders"}


def __getattr__(name: str):
    if name in _LAZY:
        import importlib

        return getattr(importlib.import_module(f".{_LAZY[name]}", __name__), name)
    raise AttributeError(f"module 'ssr_torch' has no attribute {name!r}")


def __dir__():
    return sorted(set(globals()) | set(_LAZY))

__all__ = [
    "__version__",
    "SsrError", "InputError", "InfeasibleError", "EXIT_INPUT", "EXIT_REFUTED", "EXIT_INTERRUPTED",
    "GaussianNoise", "UniformNoise", "ParameterSet", "LinearParametricSystem",
    "NonlinearParametricSystem",
    "register_model",
    "Grid", "input_levels",
    "Kernel", "make_kernel",
    "tv_gaussian", "delta1_linear", "Stage2", "stage2_linear", "compose",
    "parse", "formula_to_dfa", "DFA", "Box", "Polytope", "make_regions",
    "robust_value_iteration", "ValueIterationResult",
    "Problem", "synthesize", "SSR", "IMDP", "Best", "Recurrence", "OpenLoop", "Synthesis",
    "Certificate", "SolverOptions", "SsrOptions", "ImdpOptions", "OpenLoopOptions",
    "Abstraction", "SynthesisResult",
    "build_abstraction",
    "Controller", "BestOfController", "Trajectories", "simulate", "monte_carlo_check",
    "SsrCertificate", "ImdpCertificate", "BestCertificate", "RecurrenceCertificate",
    "OpenLoopCertificate",
    "synthesize_imdp", "ImdpSynthesis",
    "FullOrderPlant", "NoiseGain", "ReducedOrder", "ReducedController", "reduce_for",
    "compose_config", "run", "abstraction_from_config", "problem_from_config",
    "certificate_from_config", "system_from_config",
    "uncertainty_from_config",
]
