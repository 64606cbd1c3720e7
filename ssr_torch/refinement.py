"""The refined controller, closed-loop simulation and the Monte Carlo check (DESIGN §7).

Controller C = (μ*, state mappings, interface), batched over T closed loops:

* stage 1 (Thms 3–4, relation R1 = identity): x̂_k = x_k, so the nominal state is the measured one;
* stage 2 (relation ‖x̂ − x̃‖_M ≤ ρ, ‖v‖_M = ‖D^{1/2}L⁻¹v‖, D = I by default): with
  Δ = f0(x̂, û) − f0(x̃, ũ), c = Δ·min(1, (ρ−r−r_s)/‖Δ‖_M) and m̃ = snap(f0(x̃, ũ)) (m̃ = f0(x̃, ũ)
  without snapping), the grid state follows x̃⁺ = Π(m̃ + ŵ + Δ − c) = Π(x⁺ − c − (f0(x̃, ũ) − m̃)),
  ŵ = x̂⁺ − f0(x̂, û) the nominal noise. Then ‖x̂⁺ − x̃⁺‖_M ≤ ‖c‖_M + r_s + r ≤ ρ always; the
  shift γ2 = Δ − c of the noise is what δ2 pays for (DESIGN §4);
* the DFA reads the label of the real output y = Cx; ũ = μ*(x̃, q), û = ũ + K(x̂ − x̃) with the
  feedback interface (û = ũ without), u = û.

The controller never reads θ. :func:`simulate` runs C × M(θ) for any θ; :func:`monte_carlo_check`
compares the empirical satisfaction with the H-step bound V_H.
"""

from __future__ import annotations

import json
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Dict, Mapping, Optional, Sequence

import numpy as np
import torch

from . import __version__
from .coordinates import locate_rounded
from .errors import InputError
from .grid import Grid
from .interrupts import stop_on_signals
from .kernels.conv import snap_means
from .similarity import relation_metric
from .systems import sample_thetas
from .validation import number
from .spec import Box, Polytope, formula_to_dfa, make_regions, parse

__all__ = ["Controller", "BestOfController", "Trajectories", "simulate", "clopper_pearson_upper", "sample_thetas",
           "monte_carlo_check"]

CONTROLLER_FORMAT = 1


def _region_spec(region) -> dict:
    if isinstance(region, Box):
        return {"lo": list(region.lo), "hi": list(region.hi)}
    if isinstance(region, Polytope):
        return {"H": [list(r) for r in region.H], "b": list(region.b)}
    raise TypeError(type(region).__name__)


def system_spec(system) -> dict:
    """JSON description of the nominal model the controller needs (no θ beyond θ0)."""
    from .systems import LinearParametricSystem

    if isinstance(system, LinearParametricSystem):
        return {"kind": "linear", "A": system.A.tolist(), "B": system.B.tolist(),
                "E": system.E.tolist(), "C": system.C.tolist(), "theta0": system.theta0.tolist(),
                "offset": system.offset.tolist()}
    from .models import name_of

    return {"kind": "nonlinear", "model": name_of(system.f), "params": dict(system.params),
            "C": system.C.tolist(), "theta0": system.theta0.tolist()}


def nominal_from_spec(spec: dict):
    """f0(x, u) from :func:`system_spec`'s description."""
    theta0 = torch.as_tensor(spec["theta0"], dtype=torch.float64)
    if spec["kind"] == "linear":
        A, B, E = (torch.as_tensor(spec[k], dtype=torch.float64) for k in ("A", "B", "E"))
        c = E @ theta0 + torch.as_tensor(spec.get("offset", 0.0), dtype=torch.float64)
        return lambda x, u: x @ A.to(x).T + u @ B.to(x).T + c.to(x)
    from .models import get_model

    fn, params = get_model(spec["model"]).fn, spec["params"]
    return lambda x, u: fn(x, u, theta0.to(x).expand(*x.shape[:-1], -1), **params)


def output_letters(y: torch.Tensor, aps, regions) -> torch.Tensor:
    """Letter (bitmask over ``aps``, atom i at bit i) of each output y [T, p], [T]."""
    out = torch.zeros(y.shape[0], dtype=torch.long)
    for i, name in enumerate(aps):
        out |= regions[name].contains(y).long() << i
    return out


def state_letters(x: torch.Tensor, C: torch.Tensor, aps, regions, rows: dict) -> torch.Tensor:
    """Letters [T] of the exact outputs y = C x of states x [T, n]: those of fl(C x), except
    for the states within the rounding of a region row's plane, decided again in rational
    arithmetic on x and C (a point on a region's edge keeps its letter whatever C is).

    ``rows``: a cache, AP name → its region's rows (g, β, H_i) of
    :func:`ssr_torch.spec.cells.region_rows` with g and |H_i||C| as float tensors (None for an
    unbounded region)."""
    from fractions import Fraction

    from .spec.cells import region_rows

    x = torch.as_tensor(x, dtype=torch.float64)
    out = output_letters(x @ C.T, aps, regions)
    n = x.shape[1]
    u = torch.finfo(torch.float64).eps / 2
    near = torch.zeros(x.shape[0], dtype=torch.bool)
    for name in aps:
        if name not in rows:
            try:
                rows[name] = [(g, beta, torch.tensor([float(v) for v in g], dtype=torch.float64),
                               torch.tensor([abs(float(v)) for v in Hi],
                                            dtype=torch.float64) @ C.abs())
                              for g, beta, Hi in region_rows(regions[name], C.numpy(), name,
                                                             with_h=True)]
            except (OverflowError, ValueError):  # an unbounded side: its float test stands
                rows[name] = None
        for _, beta, gf, hc in rows[name] or ():
            # |H fl(C x) − H C x| ≤ γ |H||C||x| (the test's own comparison is exact for a
            # box; a polytope's adds the rounding of H y and b): widened ×8
            tol = 8 * (n + C.shape[0] + 4) * u * (x.abs() @ (hc + gf.abs()) + abs(float(beta))
                                                  + 1e-300)
            near |= (x @ gf - float(beta)).abs() <= tol
    near &= torch.isfinite(x).all(dim=1)
    for t in torch.nonzero(near).flatten().tolist():
        xf = [Fraction(float(v)) for v in x[t]]
        letter = int(out[t])
        for i, name in enumerate(aps):
            if rows[name] is None:
                continue
            inside = all(sum((gd * xd for gd, xd in zip(g, xf)), Fraction(0)) <= beta
                         for g, beta, _, _ in rows[name])
            letter = letter | (1 << i) if inside else letter & ~(1 << i)
        out[t] = letter
    return out


@dataclass
class Controller:
    """The refined controller of a synthesis result, for T closed loops at once.

    Build it with :meth:`from_abstraction`; use ``reset(x0)`` then ``u = step(x)`` at every step
    (``step`` reads the current real state; its first call after ``reset`` uses x0).

    Attributes (fixed): grid, inputs [U, m], policy [Q, N] (input index, −1 where none),
    dfa_delta [Q, 2^k], accepting [Q], initial (the DFA's initial state), aps, regions, formula,
    rho, r, r_s, snap, chol (L), C, system_spec, nominal (f0(x, u), built from system_spec when
    None), K (feedback gain or None), D (relation shape or None), K_cells ([N, m, n] a gain per
    cell, nonlinear feedback), to_grid ([n, n] T with z = T x for a full Σ, or None), plant_C
    (with to_grid: the plant's own C, whose y = C x gives the letters; None otherwise).
    Attributes (state, after ``reset``): x [T, n] (= x̂), cell [T] (grid state, −1 outside),
    q [T] (DFA state), k (steps taken), relation [T] (‖x̂ − x̃‖_Σ, always ≤ ρ),
    out_of_domain [T] bool (after ``step``: the loops that got ``fallback_input``).

    Outside its domain — the grid state has left the grid, or the DFA state is accepting (the
    task is done) or the sink (it has failed) — the controller has no certified action and
    returns ``fallback_input``, the centre of the abstract input box, and flags the loop in
    ``out_of_domain``. The certificate is unaffected: it counts leaving the grid as failure
    and ends at acceptance.
    """

    grid: Grid
    inputs: torch.Tensor
    policy: torch.Tensor
    dfa_delta: torch.Tensor
    accepting: torch.Tensor
    initial: int
    aps: tuple
    regions: Dict[str, Any]
    formula: str
    rho: float
    r: float
    r_s: float
    snap: Optional[int]
    chol: np.ndarray
    C: np.ndarray
    system_spec: dict
    nominal: Optional[Any] = None  # f0(x, u); built from system_spec when not given
    K: Optional[np.ndarray] = None  # feedback interface û = ũ + K(x̂ − x̃); None: û = ũ
    D: Optional[np.ndarray] = None  # relation shape in whitened coordinates; None: the ball
    K_cells: Optional[np.ndarray] = None  # [N, m, n] a gain per grid cell (nonlinear feedback)
    to_grid: Optional[np.ndarray] = None  # [n, n] T: the grid's coordinates z = T x (full Σ)
    # with to_grid: the plant's own output map; the letters are those of y = plant_C·x, read
    # from the plant's x (C is then the grid coordinates' C L, which rounding makes differ)
    plant_C: Optional[np.ndarray] = None

    def __post_init__(self) -> None:
        if self.nominal is None:
            self.nominal = nominal_from_spec(self.system_spec)
        Q, _ = relation_metric(self.chol, self.D)  # the relation's metric ‖v‖_M = ‖Q L⁻¹ v‖
        self._Linv = torch.as_tensor(Q @ np.linalg.inv(self.chol), dtype=torch.float64)
        self._K = None if self.K is None else torch.as_tensor(np.asarray(self.K), dtype=torch.float64)
        self._Kc = (None if self.K_cells is None else
                    torch.as_tensor(np.asarray(self.K_cells), dtype=torch.float64))
        self._centres = self.grid.centres()
        self._C = torch.as_tensor(self.C, dtype=torch.float64)
        self._T = None if self.to_grid is None else torch.as_tensor(np.asarray(self.to_grid),
                                                                      dtype=torch.float64)
        self._Cp = None if self.plant_C is None else torch.as_tensor(np.asarray(self.plant_C),
                                                                      dtype=torch.float64)
        self._rows, self._rows_plant = {}, {}  # the regions' rows (state_letters' cache)
        # applied where there is no certified action (see ``out_of_domain``): the centre of the
        # abstract input box, with no feedback term
        self.fallback_input = (self.inputs.amin(0) + self.inputs.amax(0)) / 2
        self.x = self.cell = self.q = self.out_of_domain = None
        self.k = 0

    def grid_state(self, x) -> torch.Tensor:
        """The plant's state x [T, n] in the grid's coordinates (z = T x for a full Σ, DESIGN §2)."""
        x = torch.as_tensor(x, dtype=torch.float64)
        return x if self._T is None else x @ self._T.T

    def plant_state(self, z) -> torch.Tensor:
        """Inverse of :meth:`grid_state`: points [T, n] of the grid's coordinates as plant states."""
        z = torch.as_tensor(z, dtype=torch.float64)
        return z if self._T is None else torch.linalg.solve(self._T, z.T).T

    # ------------------------------------------------------------------ construction, files
    @staticmethod
    def from_abstraction(abstraction, solution, formula: str, regions: Mapping,
                         batch: int = 0) -> "Controller":
        st2, dfa = abstraction.stage2, abstraction.dfa
        kernel = abstraction.kernel
        return Controller(
            grid=abstraction.grid, inputs=torch.as_tensor(abstraction.inputs, dtype=torch.float64),
            policy=solution.policy[batch].cpu(), dfa_delta=dfa.delta_tensor().cpu(),
            accepting=torch.tensor(dfa.accepting), initial=dfa.initial, aps=tuple(dfa.aps),
            regions=dict(regions), formula=formula, rho=st2.rho, r=st2.r, r_s=st2.r_s,
            snap=getattr(kernel, "snap", None) if kernel.name == "conv" else None,
            chol=abstraction.system.noise.chol, C=abstraction.system.C,
            system_spec=system_spec(abstraction.system), nominal=abstraction.system.nominal_mean,
            K=st2.K, D=st2.D,
            K_cells=None if abstraction.feedback_gains is None else
            abstraction.feedback_gains.cpu().numpy(), to_grid=abstraction.to_grid,
            plant_C=getattr(abstraction, "plant_C", None))

    @staticmethod
    def from_imdp(result, formula: str, regions: Mapping) -> "Controller":
        """The controller of an IMDP certificate (:func:`ssr_torch.imdp.synthesize_imdp`): the
        grid state is the cell holding x (z = T x for a full Σ; ρ = r = r_s = 0, no snapping)
        and û = ũ."""
        dfa, system = result.dfa, result.system
        return Controller(
            grid=result.grid, inputs=torch.as_tensor(result.inputs, dtype=torch.float64),
            policy=result.solution.policy[0].cpu(), dfa_delta=dfa.delta_tensor().cpu(),
            accepting=torch.tensor(dfa.accepting), initial=dfa.initial, aps=tuple(dfa.aps),
            regions=dict(regions), formula=formula, rho=0.0, r=0.0, r_s=0.0, snap=None,
            chol=getattr(system.noise, "chol", np.eye(system.state_dim)), C=system.C,
            system_spec=system_spec(system), nominal=system.nominal_mean,
            to_grid=getattr(result, "to_grid", None),
            plant_C=None if getattr(result, "to_grid", None) is None else result.plant.C)

    def save_run(self, folder: Path) -> None:
        """Write the run directory's ``controller.npz`` into ``folder``."""
        self.save(Path(folder) / "controller.npz")

    def save(self, path: Path) -> None:
        """Write ``path`` (.npz: policy, inputs, DFA table; JSON metadata inside)."""
        if self.system_spec["kind"] == "nonlinear" and self.system_spec["model"] is None:
            raise InputError("system.model", "only registered models can be saved with a "
                             "controller (ssr_torch.models.register_model)")
        meta = {
            "format": CONTROLLER_FORMAT, "version": __version__, "formula": self.formula,
            "aps": list(self.aps), "regions": {k: _region_spec(v) for k, v in self.regions.items()},
            "grid": {"lo": self.grid.lo.tolist(), "hi": self.grid.hi.tolist(),
                     "cells": list(self.grid.cells)},
            "rho": self.rho, "r": self.r, "r_s": self.r_s, "snap": self.snap,
            "chol": np.asarray(self.chol).tolist(), "C": np.asarray(self.C).tolist(),
            "system": self.system_spec, "initial": self.initial,
            "K": None if self.K is None else np.asarray(self.K).tolist(),
            "D": None if self.D is None else np.asarray(self.D).tolist(),
            "to_grid": None if self.to_grid is None else np.asarray(self.to_grid).tolist(),
            "plant_C": None if self.plant_C is None else np.asarray(self.plant_C).tolist(),
        }
        extra = {} if self.K_cells is None else {"K_cells": np.asarray(self.K_cells)}
        try:
            fh = open(path, "wb")
        except OSError as err:
            raise InputError("path", f"cannot write the controller to {path}: "
                             f"{err.strerror}") from None
        with fh:
            np.savez_compressed(fh, policy=self.policy.numpy(), inputs=self.inputs.numpy(),
                                dfa_delta=self.dfa_delta.numpy(),
                                accepting=self.accepting.numpy(), meta=np.array(json.dumps(meta)),
                                **extra)

    @staticmethod
    def load(path: Path) -> "Controller":
        """Read a file written by :meth:`save`; refuses other formats and versions."""
        path = Path(path)
        if not path.exists():
            raise InputError("controller", f"no controller file at {path}")
        try:
            data = np.load(path, allow_pickle=False)
            meta = json.loads(str(data["meta"]))
        except Exception as err:
            raise InputError("controller", f"{path} is not a controller file ({err})") from None
        if str(meta.get("format", "")).startswith("ssr_torch.recurrence_controller"):
            raise InputError("controller", f"{path} is a recurrence certificate's controller "
                             "(u* per cell of W): ssr-validate reruns its fixpoint; "
                             "Controller.load reads the DFA certificates' controllers")
        if meta.get("format") != CONTROLLER_FORMAT or meta.get("version") != __version__:
            raise InputError("controller", f"{path} was written by ssr_torch {meta.get('version')} "
                             f"(format {meta.get('format')}); this is {__version__} "
                             f"(format {CONTROLLER_FORMAT}): synthesize again")
        try:
            dfa = formula_to_dfa(parse(meta["formula"]), meta["aps"])
            if not np.array_equal(dfa.delta_tensor().numpy(), data["dfa_delta"]):
                raise InputError("controller", "the stored automaton does not match its formula")
            g = meta["grid"]
            ctrl = Controller(
                grid=Grid(g["lo"], g["hi"], g["cells"]), inputs=torch.as_tensor(data["inputs"]),
                policy=torch.as_tensor(data["policy"]), dfa_delta=torch.as_tensor(data["dfa_delta"]),
                accepting=torch.as_tensor(data["accepting"]), initial=meta["initial"],
                aps=tuple(meta["aps"]), regions=make_regions(meta["regions"], len(meta["C"])),
                formula=meta["formula"], rho=meta["rho"], r=meta["r"], r_s=meta["r_s"],
                snap=meta["snap"], chol=np.asarray(meta["chol"]), C=np.asarray(meta["C"]),
                system_spec=meta["system"], K=None if meta["K"] is None else np.asarray(meta["K"]),
                D=None if meta["D"] is None else np.asarray(meta["D"]),
                K_cells=data["K_cells"] if "K_cells" in data.files else None,
                to_grid=None if meta.get("to_grid") is None else np.asarray(meta["to_grid"]),
                plant_C=None if meta.get("plant_C") is None else np.asarray(meta["plant_C"]))
        except InputError as err:  # a field of the file: say that the file is at fault
            if err.field == "controller":
                raise
            raise InputError("controller", f"{path}: {err}") from None
        except (KeyError, TypeError, ValueError, IndexError) as err:
            raise InputError("controller", f"{path} is an incomplete or damaged controller "
                             f"file ({err})") from None
        Q, N, U = int(ctrl.dfa_delta.shape[0]), ctrl.grid.n_cells, int(ctrl.inputs.shape[0])
        pol = ctrl.policy
        if tuple(pol.shape) != (Q, N) or pol.dtype.is_floating_point or \
                bool(((pol < -1) | (pol >= U)).any()):
            raise InputError("controller", f"{path}: its policy is not [{Q}, {N}] input indices "
                             f"in −1…{U - 1} (a damaged file)")
        return ctrl

    # ------------------------------------------------------------------ running
    def letters(self, x: torch.Tensor) -> torch.Tensor:
        """Letter (bitmask over ``aps``) of the real output y = Cx, [T], for states x in the
        grid's coordinates (see :meth:`plant_letters`)."""
        return state_letters(x, self._C, self.aps, self.regions, self._rows)

    def plant_letters(self, x: torch.Tensor) -> torch.Tensor:
        """Letters [T] of the plant's states x [T, n] (its own coordinates): y = plant_C·x on
        a whitened grid (exact where the user's C is: a point on a region's edge keeps its
        letter), else :meth:`letters`."""
        x = torch.as_tensor(x, dtype=torch.float64)
        if self._Cp is None:
            return self.letters(self.grid_state(x))
        return state_letters(x, self._Cp, self.aps, self.regions, self._rows_plant)

    def reset(self, x0: torch.Tensor) -> None:
        """Start T closed loops at x0 [T, n] (inside the grid: x̃0 = Π(x0), x̂0 = x0)."""
        x_plant = torch.as_tensor(x0, dtype=torch.float64)
        x0 = self.grid_state(x0)
        if x0.ndim != 2 or x0.shape[1] != self.grid.dim:
            raise InputError("x0", f"must be [T, {self.grid.dim}], got {tuple(x0.shape)}")
        # z = T x rounds differently here and in the grid's corners (numpy): an x0 of X whose
        # z lies outside by rounding is in the grid (its exact z is)
        cell = (self.grid.locate(x0) if self._T is None
                else locate_rounded(self.grid, x0, x_plant, self.to_grid))
        if bool((cell < 0).any()):
            i = int(torch.nonzero(cell < 0)[0])
            raise InputError("x0", f"initial state {x_plant[i].tolist()} is outside the grid "
                             "domain")
        self.x, self.cell, self.k = x0.clone(), cell, 0
        self.q = self.dfa_delta[self.initial, self.plant_letters(x_plant)]
        self._pending = False

    def observe(self, x_next: torch.Tensor) -> None:
        """State mappings after the plant moved to x_{k+1} [T, n] (stage 1: x̂ = x; stage 2
        coupling; DFA on the real label). ``step`` calls it itself when it was not called."""
        if not self._pending:
            raise RuntimeError("observe() follows a step()")
        letter = self.plant_letters(x_next)
        x_next = self.grid_state(x_next)
        inside = self.cell >= 0
        xt = self._centres[self.cell.clamp(min=0)]
        m = self.nominal(xt, self._ut)  # f0(x̃, ũ)
        m_snap = snap_means(self.grid, m, self.snap)[0] if self.snap else m
        delta = self.nominal(self.x, self._u) - m  # Δ = f0(x̂, û) − f0(x̃, ũ)
        budget = self.rho - self.r - self.r_s
        norm = torch.linalg.vector_norm(delta @ self._Linv.T, dim=-1, keepdim=True)
        c = delta * torch.clamp(budget / norm.clamp(min=1e-300), max=1.0)
        target = x_next - c - (m - m_snap)
        cell = self.grid.locate(target)
        self.cell = torch.where(inside, cell, torch.full_like(cell, -1))
        self.x = x_next.clone()
        self.q = self.dfa_delta[self.q, letter]
        self.k += 1
        self._pending = False

    def step(self, x: torch.Tensor) -> torch.Tensor:
        """Read the current real state x_k [T, n] and return u_k [T, m] (never reads θ)."""
        if self.q is None:
            raise RuntimeError("call reset(x0) first")
        if self._pending:
            self.observe(x)  # the plant's x: observe maps it to grid coordinates itself
        x = self.grid_state(x)
        idx = self.policy[self.q, self.cell.clamp(min=0)]
        # no certified action: the grid state left the grid, or q is accepting or the sink
        self.out_of_domain = (self.cell < 0) | (idx < 0)
        ut = self.inputs[idx.clamp(min=0)]  # ũ = μ*(x̃, q)
        self._ut = torch.where(self.out_of_domain[:, None], self.fallback_input, ut)
        self._u = self._ut
        if self._K is not None or self._Kc is not None:
            # û = ũ + K(x̂ − x̃), x̂ = x; where x̃ left the grid: ũ only
            xt = self._centres[self.cell.clamp(min=0)]
            if self._Kc is not None:  # the gain of the current grid cell
                fb = torch.einsum("tmn,tn->tm", self._Kc[self.cell.clamp(min=0)], x - xt)
            else:
                fb = (x - xt) @ self._K.T
            self._u = self._ut + torch.where(self.out_of_domain[:, None], torch.zeros_like(fb), fb)
        self._pending = True
        return self._u.clone()

    @property
    def relation(self) -> torch.Tensor:
        """‖x̂ − x̃‖_M per loop (the relation's metric; inf where the grid state left the grid)."""
        xt = self._centres[self.cell.clamp(min=0)]
        d = torch.linalg.vector_norm((self.x - xt) @ self._Linv.T, dim=-1)
        return torch.where(self.cell >= 0, d, torch.full_like(d, float("inf")))

    @property
    def done(self) -> torch.Tensor:
        """Loops whose DFA state is accepting, [T] bool."""
        return self.accepting[self.q]


class BestOfController:
    """Two certified controllers for the same plant; from each x0 the one whose bound is higher
    (``use_second`` per grid cell of the first) runs the whole loop (issue: the best of both).

    It has the interface :func:`simulate` and :func:`monte_carlo_check` use: ``grid``,
    ``reset``, ``step``, ``observe``, ``q``, ``done``, ``plant_state``.
    """

    def __init__(self, first: Controller, second: Controller, use_second: torch.Tensor) -> None:
        self.first, self.second = first, second
        self.use_second = torch.as_tensor(use_second, dtype=torch.bool).reshape(-1)
        self.grid, self.to_grid = first.grid, first.to_grid
        self.plant_state, self.grid_state = first.plant_state, first.grid_state
        self._pick = None

    @property
    def inputs(self) -> torch.Tensor:
        """[U, m] the first controller's finite inputs (arrays.npz's ``inputs``)."""
        return self.first.inputs

    def save_run(self, folder: Path) -> None:
        """``controller.npz`` (the first) and ``controller_imdp.npz`` (the second) in
        ``folder``; ``use_second`` is arrays.npz's ``use_imdp``."""
        self.first.save(Path(folder) / "controller.npz")
        self.second.save(Path(folder) / "controller_imdp.npz")

    def reset(self, x0: torch.Tensor) -> None:
        self.first.reset(x0)
        self.second.reset(x0)
        self._pick = self.use_second[self.first.cell]  # the cell reset located (and took)

    def step(self, x: torch.Tensor) -> torch.Tensor:
        return torch.where(self._pick[:, None], self.second.step(x), self.first.step(x))

    def observe(self, x_next: torch.Tensor) -> None:
        self.first.observe(x_next)
        self.second.observe(x_next)

    @property
    def q(self) -> torch.Tensor:
        return torch.where(self._pick, self.second.q, self.first.q)

    @property
    def done(self) -> torch.Tensor:
        return torch.where(self._pick, self.second.done, self.first.done)


class GridStateController:
    """What the one-pass certificates' controllers share (recurrence, the open loop): the plant's
    own coordinates on ``grid`` (no whitening), the cells of x0 at ``reset``, no task end (they
    judge their claims themselves), a ``controller.npz`` with the grid and the formula. The
    protocol :func:`simulate` uses; subclasses give ``step`` (and ``observe`` where they track
    the state's cell)."""

    to_grid = None
    #: ``controller.npz``'s format tag
    format: str = ""

    def __init__(self, grid: Grid, formula: str) -> None:
        self.grid, self.formula = grid, formula
        self.cell = self.q = None

    def grid_state(self, x) -> torch.Tensor:
        return torch.as_tensor(x, dtype=torch.float64)

    plant_state = grid_state

    def reset(self, x0: torch.Tensor) -> None:
        self.cell = self.grid.locate_initial(x0)
        self.q = torch.zeros(len(self.cell), dtype=torch.long)

    def observe(self, x_next: torch.Tensor) -> None:
        pass

    @property
    def done(self) -> torch.Tensor:
        return torch.zeros(len(self.cell), dtype=torch.bool)

    def _save(self, folder: Path, **arrays: np.ndarray) -> None:
        """``controller.npz`` in ``folder``: ``arrays`` and the meta (format, version, formula,
        grid)."""
        meta = {"format": self.format, "version": __version__, "formula": self.formula,
                "grid": self.grid.as_dict()}
        with open(Path(folder) / "controller.npz", "wb") as fh:
            np.savez_compressed(fh, **arrays, meta=np.array(json.dumps(meta)))


@dataclass(frozen=True)
class Trajectories:
    """x [H+1, T, n], u [H, T, m], q [H+1, T], accepted_at [T] (first k with q_k accepting, −1)."""

    x: torch.Tensor
    u: torch.Tensor
    q: torch.Tensor
    accepted_at: torch.Tensor

    @property
    def accepted(self) -> torch.Tensor:
        return self.accepted_at >= 0


def simulate(system, controller: Controller, x0: torch.Tensor, theta: torch.Tensor,
             horizon: int, seed: int = 0, stop: Optional[dict] = None) -> Trajectories:
    """Closed loop C × M(θ): x⁺ = f(x, u; θ) + w, w ~ N(0, Σ), for T loops and H steps.

    Args:
        system: the plant M(θ) (its f, Σ and C).
        controller: the refined controller (it never reads θ).
        x0: [T, n] initial states.
        theta: [T, k] or [k], the true parameters: only the plant sees them.
        horizon: H, the steps simulated.
        seed: of the noise.
        stop: a flag of :func:`ssr_torch.interrupts.stop_on_signals`: when set, the
            simulation ends after the current step (fewer than H steps, at least one: the
            caller discards it).
    Returns:
        the :class:`Trajectories`.
    """
    _check_loop(system, controller)
    horizon = number("horizon", horizon, integer=True, lo=1)
    seed = number("seed", seed, integer=True)
    x = torch.as_tensor(x0, dtype=torch.float64)
    if x.ndim != 2 or x.shape[0] < 1:
        raise InputError("x0", f"must be [T, n] initial states (one row per loop), got "
                         f"{list(x.shape)}")
    T, n = x.shape
    th = _thetas("theta", system, theta)
    if th.shape[0] not in (1, T):
        raise InputError("theta", f"must be [k] or [T, k] with T = {T} loops, got "
                         f"{list(th.shape)}")
    outside = _outside_theta(system.theta_set, th.numpy())
    if outside is not None:
        warnings.warn(f"θ = {outside.tolist()} lies outside the Θ of the system passed (for a "
                      "certificate of one Θ among several, pass certificate.plant): the "
                      "certificate says nothing about these loops", stacklevel=2)
    return run_loops(system, controller, x, th, horizon, seed, stop)


def _inside_theta(theta_set, theta: np.ndarray) -> bool:
    """θ [k] in Θ up to :data:`THETA_SLACK` relative to its size (a float32 40.1 is
    40.0999985)."""
    return bool(theta_set.contains(theta, tol=THETA_SLACK * max(1.0, float(np.abs(theta).max(
        initial=0.0)))))


def _outside_theta(theta_set, thetas: np.ndarray) -> Optional[np.ndarray]:
    """A row of θ [M, k] outside Θ, or None: rows outside Θ's bounding box at once, then an
    exact test of up to :data:`THETA_ROWS` distinct rows (a polytope's is an LP each; per-loop
    parameters are not all tested)."""
    slack = THETA_SLACK * np.maximum(1.0, np.abs(thetas).max(axis=1, keepdims=True))
    box = (thetas < np.asarray(theta_set.lo) - slack) | (thetas > np.asarray(theta_set.hi) + slack)
    if box.any():
        return thetas[np.nonzero(box.any(axis=1))[0][0]]
    if theta_set.is_box:
        return None
    for t in np.unique(thetas, axis=0)[:THETA_ROWS]:
        if not _inside_theta(theta_set, t):
            return t
    return None


#: how far a θ given to :func:`simulate` or :func:`monte_carlo_check` may lie outside Θ, relative
#: to max(1, |θ|), and still count as inside (a float32 0.09 is 0.0900000036)
THETA_SLACK = 1e-6
#: the distinct θ rows :func:`simulate` tests exactly against a Θ that is not a box
THETA_ROWS = 64


def run_loops(system, controller, x: torch.Tensor, theta: torch.Tensor, horizon: int,
              seed: int = 0, stop: Optional[dict] = None) -> Trajectories:
    """:func:`simulate` without its checks (x [T, n] float64, θ [1 or T, k]), for the Monte
    Carlo checks, which also simulate θ outside Θ on purpose (reported, not counted)."""
    gen = torch.Generator().manual_seed(int(seed))
    x = torch.as_tensor(x, dtype=torch.float64)
    T = x.shape[0]
    th = torch.as_tensor(theta, dtype=torch.float64).reshape(-1, theta.shape[-1]).expand(T, -1)
    controller.reset(x)
    xs, us, qs = [x], [], [controller.q.clone()]
    accepted_at = torch.where(controller.done, 0, -1)
    for k in range(horizon):
        if k and stop is not None and stop["set"]:
            break
        u = controller.step(x)
        x = system.mean(x, u, th) + system.noise.sample(T, gen)
        controller.observe(x)
        xs.append(x)
        us.append(u)
        qs.append(controller.q.clone())
        accepted_at = torch.where((accepted_at < 0) & controller.done, k + 1, accepted_at)
    return Trajectories(torch.stack(xs), torch.stack(us), torch.stack(qs), accepted_at)


def clopper_pearson_upper(successes: np.ndarray, trials: int, alpha: float) -> np.ndarray:
    """One-sided (1 − α) Clopper–Pearson upper confidence bound of a binomial proportion."""
    from scipy.stats import beta

    s = np.asarray(successes)
    out = beta.ppf(1.0 - alpha, s + 1, np.maximum(trials - s, 1e-300))
    return np.where(s >= trials, 1.0, out)


def monte_carlo_check(system, controller: Controller, bound_H: np.ndarray, thetas: np.ndarray,
                      *, horizon: int, cells: int = 20, trajectories: int = 500,
                      alpha: float = 0.01, seed: int = 0, inside: Optional[Sequence[bool]] = None,
                      chunk: int = 200_000) -> dict:
    """Estimate P(accept within H steps) and check it against the H-step bound V_H.

    For every θ and each of ``cells`` cells with a positive bound, ``trajectories`` loops start
    at uniform points of the cell. The certificate claims P ≥ V_H(cell). A check fails when the
    one-sided Clopper–Pearson *upper* confidence bound of P, at level α/m (Bonferroni over the m
    checks), lies below V_H: then the data contradict the certificate with confidence 1 − α
    overall. The margin of a check is (that upper bound) − V_H.

    Args:
        system: the plant M(θ).
        controller: the refined controller of the certificate.
        bound_H: [N] the H-step satisfaction bound per cell.
        thetas: [M, k] parameters to test (vertices of Θ and interior points).
        horizon: H.
        cells: initial cells with a positive bound, per θ.
        trajectories: closed loops per cell and θ.
        alpha: the overall confidence 1 − alpha (Bonferroni over the checks).
        seed: of the initial points and the noise.
        inside: per θ, whether it lies in Θ (checks outside Θ are reported, not counted).
        chunk: loops simulated at once (memory).

    SIGINT or SIGTERM stop it between simulation steps: the θ under way is dropped, the
    report covers the θ completed (``interrupted: true``; the Bonferroni level stays the one
    of every planned check, which is conservative).
    """
    _check_loop(system, controller)
    N = controller.grid.n_cells
    try:
        bound_H = np.asarray(bound_H.cpu() if isinstance(bound_H, torch.Tensor) else bound_H,
                             dtype=np.float64)
    except (TypeError, ValueError):
        raise InputError("bound_H", f"must be the H-step bound per cell, [{N}] values in "
                         f"[0, 1] (Certificate.horizon_bound), got "
                         f"{type(bound_H).__name__}") from None
    if bound_H.shape != (N,):
        hint = " (a map over the grid: .reshape(-1))" if bound_H.size == N else ""
        raise InputError("bound_H", f"must be the H-step bound per cell, [{N}] values "
                         f"(Certificate.horizon_bound), got {list(bound_H.shape)}{hint}")
    if not np.all((bound_H >= 0) & (bound_H <= 1)):
        raise InputError("bound_H", f"must lie in [0, 1], got values in "
                         f"[{np.nanmin(bound_H):.9g}, {np.nanmax(bound_H):.9g}]"
                         + (" and nan" if np.isnan(bound_H).any() else ""))
    th = _thetas("thetas", system, thetas, empty=True).numpy()
    horizon = number("horizon", horizon, integer=True, lo=1)
    cells = number("cells", cells, integer=True, lo=1)
    trajectories = number("trajectories", trajectories, integer=True, lo=1)
    chunk = number("chunk", chunk, integer=True, lo=1)
    seed = number("seed", seed, integer=True, lo=0)
    number("alpha", alpha, lo=0.0, hi=1.0, lo_open=True, hi_open=True)
    if inside is None:  # a θ outside Θ is reported, not counted against the certificate
        inside = [_inside_theta(system.theta_set, t) for t in th]
        if not all(inside):
            warnings.warn(f"{len(inside) - sum(inside)} of the {len(inside)} θ lie outside the "
                          "Θ of the system passed: reported, not counted against the "
                          "certificate (inside=[...] counts them; for a certificate of one Θ "
                          "among several, pass certificate.plant)", stacklevel=2)
    else:
        inside = [bool(f) for f in inside]
        if len(inside) != len(th):
            raise InputError("inside", f"must hold one flag per θ ({len(th)}), got "
                             f"{len(inside)}")
    with stop_on_signals() as stop:
        return _monte_carlo_check(system, controller, bound_H, th, horizon, cells,
                                  trajectories, alpha, seed, inside, chunk, stop)


def _check_loop(system, controller) -> None:
    """Refuse a closed loop without a plant or a controller (a certificate given for its
    controller is the likely slip)."""
    if not all(hasattr(system, a) for a in ("mean", "noise", "theta_set")):
        raise InputError("system", f"must be the plant (an ssr_torch system), got "
                         f"{type(system).__name__}")
    if not all(hasattr(controller, a) for a in ("reset", "step", "grid")):
        hint = (" (a certificate: pass certificate.controller())"
                if hasattr(controller, "controller") else "")
        raise InputError("controller", f"must be a controller with reset and step, got "
                         f"{type(controller).__name__}{hint}")


def _thetas(field: str, system, theta, empty: bool = False) -> torch.Tensor:
    """θ given as [k] or [M, k] (a number where k = 1), checked against the system's parameter
    dimension: [M, k] (M = 0 only where ``empty``)."""
    try:
        th = torch.as_tensor(np.asarray(theta.cpu() if isinstance(theta, torch.Tensor)
                                        else theta, dtype=np.float64))
    except (TypeError, ValueError):
        raise InputError(field, f"must be parameters θ [k] or [M, k], got "
                         f"{type(theta).__name__}") from None
    k = system.theta_set.dim
    th = th.reshape(1, -1) if th.ndim == 1 or (th.ndim == 0 and k == 1) else th
    if th.ndim != 2 or th.shape[1] != k or th.shape[0] < (0 if empty else 1) or \
            not bool(th.isfinite().all()):
        raise InputError(field, f"must be finite parameters θ [{k}] or [M, {k}], got "
                         f"{list(th.shape)}")
    return th


def _monte_carlo_check(system, controller, bound_H, thetas, horizon, cells, trajectories,
                       alpha, seed, inside, chunk, stop) -> dict:
    grid = controller.grid
    rng = np.random.default_rng(seed)
    positive = np.nonzero(bound_H > 0)[0]
    inside = list(inside)
    if stop["set"]:  # the H-step bound was cut short (its zeros say nothing): no check ran
        planned = int(sum(inside)) * cells  # the plan: its cells per θ (the bound was cut)
        return {"checks": 0, "planned_checks": planned, "violations": 0, "worst_margin": None,
                "per_theta": [], "interrupted": True,
                "note": "interrupted before the first check"}
    if len(positive) == 0:
        return {"checks": 0, "violations": 0, "worst_margin": None, "per_theta": [],
                "note": "no cell has a positive bound"}
    chosen = rng.choice(positive, size=min(cells, len(positive)), replace=False)
    m = int(sum(inside)) * len(chosen)
    level = alpha / max(m, 1)
    centres = grid.centres().numpy()[chosen]
    per_theta, rows = [], []
    for i, th in enumerate(np.atleast_2d(thetas)):
        x0 = (centres[:, None, :] + (rng.uniform(-0.5, 0.5, size=(len(chosen), trajectories,
                                                                 grid.dim)) * grid.width))
        x0 = controller.plant_state(x0.reshape(-1, grid.dim)).numpy()
        acc = []
        for s in range(0, len(x0), chunk):
            tr = run_loops(system, controller, torch.as_tensor(x0[s:s + chunk]),
                           torch.as_tensor(th), horizon, seed=seed + 7919 * i + s, stop=stop)
            if stop["set"]:
                break
            acc.append(tr.accepted.numpy())
        if stop["set"]:
            break
        succ = np.concatenate(acc).reshape(len(chosen), trajectories).sum(axis=1)
        est = succ / trajectories
        upper = clopper_pearson_upper(succ, trajectories, level)
        margin = upper - bound_H[chosen]
        viol = int((margin < 0).sum()) if inside[i] else 0
        per_theta.append({"theta": np.asarray(th).tolist(), "inside": bool(inside[i]),
                          "violations": viol, "worst_margin": float(margin.min()),
                          "mean_estimate": float(est.mean()),
                          "mean_bound": float(bound_H[chosen].mean())})
        rows.append({"theta": i, "bound": bound_H[chosen], "estimate": est, "upper": upper})
    counted = [p for p in per_theta if p["inside"]]
    return {
        "checks": len(counted) * len(chosen), "planned_checks": m,
        "interrupted": bool(stop["set"]),
        "violations": int(sum(p["violations"] for p in counted)),
        "worst_margin": float(min(p["worst_margin"] for p in counted)) if counted else None,
        "alpha": alpha, "horizon": horizon, "trajectories": trajectories,
        "cells": [int(c) for c in chosen], "per_theta": per_theta, "_rows": rows,
    }
