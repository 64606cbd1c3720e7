"""ssr_torch: correct-by-design control of parametric stochastic systems, in PyTorch.

The public API is listed here; everything else is private and may change.
"""

__version__ = "0.1.0"

from .errors import InfeasibleError, InputError, SsrError
from .grid import Grid, input_levels
from .kernels import Kernel, make_kernel
from .pipeline import Abstraction, SolverOptions, SynthesisResult, build_abstraction, synthesize
from .similarity import Stage2, compose, delta1_linear, stage2_linear, tv_gaussian
from .spec import DFA, Box, Polytope, formula_to_dfa, make_regions, parse
from .synthesis import ValueIterationResult, robust_value_iteration
from .systems import GaussianNoise, LinearParametricSystem, ParameterSet

__all__ = [
    "__version__",
    "SsrError", "InputError", "InfeasibleError",
    "GaussianNoise", "ParameterSet", "LinearParametricSystem",
    "Grid", "input_levels",
    "Kernel", "make_kernel",
    "tv_gaussian", "delta1_linear", "Stage2", "stage2_linear", "compose",
    "parse", "formula_to_dfa", "DFA", "Box", "Polytope", "make_regions",
    "robust_value_iteration", "ValueIterationResult",
    "SolverOptions", "Abstraction", "SynthesisResult", "build_abstraction", "synthesize",
]
