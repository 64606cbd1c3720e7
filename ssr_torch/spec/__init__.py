"""Specifications (DESIGN §5): scLTL formulas, their DFAs, output regions and ε-inflated labels.

    parse("!p2 U p1")  →  formula_to_dfa(formula, aps)  →  DFA
    make_regions({...}, dim)  →  ap_status(y, ε, regions, dfa.aps)  →  letter_masks
        →  successor_masks(dfa, letters)  (τ̄ of DESIGN §6 as a [Q, Q, N] mask)
"""

from ssr_torch.spec.dfa import DFA, formula_to_dfa, spec_dfa
from ssr_torch.spec.formula import (FALSE, TRUE, And, Const, Formula, Globally, Next, NotProp, Or,
                                    Prop, Until, atoms, parse)
from ssr_torch.spec.labels import MAY, MUST, NONE, ap_status, letter_masks, successor_masks
from ssr_torch.spec.regions import Box, Polytope, Region, make_region, make_regions

__all__ = ["DFA", "formula_to_dfa", "spec_dfa", "Formula", "Const", "Prop", "NotProp", "And", "Or", "Until",
           "Next", "Globally", "TRUE", "FALSE", "atoms", "parse", "Box", "Polytope", "Region",
           "make_region", "make_regions", "NONE", "MAY", "MUST", "ap_status", "letter_masks",
           "successor_masks"]
