"""The interval-MDP abstraction and its robust value iteration (DESIGN §10), beside the SSR one.

For every cell n, input u and successor cell j the abstraction holds sound bounds
P̲(j | n, u) ≤ P(x⁺ ∈ cell j | x, u, θ) ≤ P̄(j | n, u) for all x ∈ cell n and θ ∈ Θ, and the
value iteration lets nature pick the worst distribution inside them. One module per concept:

* :mod:`~ssr_torch.imdp.kernel`: :class:`IntervalKernel`, the bounds as per-axis factors of
  windowed rows, its rounding margins and contractions;
* :mod:`~ssr_torch.imdp.plan`: the order of those contractions (:class:`ContractionPlan` of
  typed :class:`AxisStep` and :class:`BoxGather` stages);
* :mod:`~ssr_torch.imdp.bands`: their GEMM steps in bands of axis-rows (only the columns the
  windows cover);
* :mod:`~ssr_torch.imdp.boxes`: their window-box gather (the axes the steps leave, jointly
  per tuple of axis-rows);
* :mod:`~ssr_torch.imdp.bounds`: the mean boxes, their lattice and the transition bounds
  (:func:`imdp_bounds`);
* :mod:`~ssr_torch.imdp.backups`: the ``sort`` (O-maximisation), ``dual`` and ``product``
  backups and their memory plan (:func:`plan_backup`, :class:`BackupPlan`);
* :mod:`~ssr_torch.imdp.iteration`: the robust value iteration (:func:`imdp_value_iteration`);
* :mod:`~ssr_torch.imdp.synthesis`: the entry point (:func:`synthesize_imdp`,
  :func:`imdp_abstraction`, :class:`ImdpSynthesis`).

The exact letters of cells are :mod:`ssr_torch.spec.cells`.

    synthesize_imdp(system, grid, formula, regions)
        = imdp_abstraction (cell letters → τ̄, imdp_bounds → IntervalKernel)
        → plan_backup → imdp_value_iteration → ImdpSynthesis

Shapes: rows r = u·N + n (input-major, like the SSR kernels), N cells, U inputs, window W_d per
axis, S = ∏_d W_d listed successors per row, Q DFA states.
"""

from .backups import BackupPlan, o_maximise, plan_backup
from .bounds import bounds_bytes, imdp_bounds, mean_boxes, mean_lattice
from .iteration import imdp_value_iteration
from .kernel import IntervalKernel
from .plan import AxisStep, BoxGather, ContractionPlan
from .synthesis import (ImdpSynthesis, cell_status, imdp_abstraction,
                        imdp_successors, initial_successors, synthesize_imdp)

__all__ = ["IntervalKernel", "ContractionPlan", "AxisStep", "BoxGather", "mean_boxes",
           "imdp_bounds", "mean_lattice", "bounds_bytes", "o_maximise", "plan_backup",
           "BackupPlan", "imdp_value_iteration", "ImdpSynthesis", "synthesize_imdp",
           "imdp_abstraction", "cell_status", "imdp_successors", "initial_successors"]
