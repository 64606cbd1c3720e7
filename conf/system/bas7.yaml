# @package _global_
# Building automation system, 7-D (ARCH-COMP 2019 stochastic category, CS2BAS), certified through
# a 2-D reduced model (DESIGN §13; issue 25). x⁺ = A x + B u + Q + B_w w, y = x1, w ~ N(μ, Σ_w)
# with ArchComp's μ = (9, 15, 500, 500, 35, 35) and Σ_w = diag(1, 1, 100, 100, 5, 5) (a
# covariance; ArchCompStochasticModels.jl building_automation_system.jl, cs2_bas). x1, x2 zone
# temperatures, x3..x7 wall and radiator temperatures; u ∈ [15, 22] the supply air temperature.
# Safety: x1 ∈ [19.5, 20.5] at steps 0..6 (N = 6; the first letter is x0's label). Published:
# (ε, δ)-abstraction with truncated noise > 0.9994 (0.51 s), SReachTools 0.9999 (open loop);
# IMPaCT 107 163 states, 92 GB, 3.5 h for the bounds alone (a full grid: ≈ 17·10⁹ cells).
# The noise B_w w has rank 4 in 7 dimensions (x7 has none): singular, so the plant is given by
# its gain (system.noise_gain = B_w, system.noise_cov = Σ_w, w = B_w v) and is never gridded.
# The constant Q + B_w μ enters as E θ with E = I, θ0 = Q + B_w μ; Θ = {θ0} here. Parametric
# version: the zone offsets unknown within ±r, system.theta_radius=[r,r,0,0,0,0,0] (their part
# along the reduced model is δ1 of its stage 1, the rest goes into ε_r).
# The reduced model's coordinates are (y, z) with y = x1 (the grid's first axis: the safe band)
# and z a combination of unit noise variance per step, uncorrelated with y's; it is built around
# the equilibrium at u_r = 17.585 (x1 = 20 there), which is also x0.
system:
  kind: linear
  name: bas7
  A: [[0.9678, 0.0, 0.0036, 0.0, 0.0036, 0.0, 0.0036],
      [0.0, 0.9682, 0.0, 0.0034, 0.0, 0.0034, 0.0034],
      [0.0106, 0.0, 0.9494, 0.0, 0.0, 0.0, 0.0],
      [0.0, 0.0097, 0.0, 0.9523, 0.0, 0.0, 0.0],
      [0.0106, 0.0, 0.0, 0.0, 0.9494, 0.0, 0.0],
      [0.0, 0.0097, 0.0, 0.0, 0.0, 0.9523, 0.0],
      [0.0106, 0.0097, 0.0, 0.0, 0.0, 0.0, 0.9794]]
  B: [[0.0195], [0.0200], [0.0], [0.0], [0.0], [0.0], [0.0]]
  E: [[1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0], [0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0],
      [0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0], [0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0],
      [0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0], [0.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0],
      [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0]]
  C: [[1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0]]
  noise_gain: [[0.0, 0.0, 1.93809268727258e-05, 0.0, 0.00194098374232017, 0.0],
               [0.0, 0.0, 0.0, 5.77690735355876e-07, 0.0, 0.00149272446097720],
               [0.0458702172680378, 0.0, 0.0, 0.0, 0.0, 0.0],
               [0.0424838359439877, 0.0, 0.0, 0.0, 0.0, 0.0],
               [0.0, 0.0397464228657784, 0.0, 0.0, 0.0, 0.0],
               [0.0, 0.0377149901840099, 0.0, 0.0, 0.0, 0.0],
               [0.0, 0.0, 0.0, 0.0, 0.0, 0.0]]
  noise_cov: [[1.0, 0.0, 0.0, 0.0, 0.0, 0.0], [0.0, 1.0, 0.0, 0.0, 0.0, 0.0],
              [0.0, 0.0, 100.0, 0.0, 0.0, 0.0], [0.0, 0.0, 0.0, 100.0, 0.0, 0.0],
              [0.0, 0.0, 0.0, 0.0, 5.0, 0.0], [0.0, 0.0, 0.0, 0.0, 0.0, 5.0]]
  # θ0 = Q + B_w μ, Q = (0.0493, −0.0055, 0.0387, 0.0189, 0.011, 0.0108, 0.0109)
  theta0: [0.12692489441756885, 0.04703420150187994, 0.4515319554123402, 0.4012545234958893,
           0.6071963429866759, 0.5765248527601485, 0.0109]
  theta_lo: [0.12692489441756885, 0.04703420150187994, 0.4515319554123402, 0.4012545234958893,
             0.6071963429866759, 0.5765248527601485, 0.0109]
  theta_hi: [0.12692489441756885, 0.04703420150187994, 0.4515319554123402, 0.4012545234958893,
             0.6071963429866759, 0.5765248527601485, 0.0109]
  input_lo: [15.0]
  input_hi: [22.0]
spec:
  formula: "G[<=6] safe"
  regions:
    safe: {lo: [19.5], hi: [20.5]}
grid:
  lo: [19.5, -12.0]
  hi: [20.5, 12.0]
  cells: [500, 60]
  inputs_per_axis: 9
abstraction:
  eps2: null
  reduce_to: 2
  reduce_delta: 1.0e-7   # per step: 6 steps cost ≤ 6·10⁻⁷
  reduce_input_ref: [17.585175411925384]
tracking:
  # the equilibrium at u_r (x1 = 20)
  points: [[20.0, 17.532556243366134, 13.113279751232026, 11.977365179382415, 16.189651047167516,
            15.651795562280935, 19.076009493235553]]
  slice: null
solver:
  backend: conv   # the exact kernel's windows (z: 60 cells of unit noise) need 10 GiB per sweep
