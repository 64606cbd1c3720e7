# @package _global_
# Building automation system, 4-D (ARCH-COMP 2019 stochastic category, CS1BAS; StocHy's case
# study 1): Δ = 15 min, x⁺ = A x + B u + Q + Σ_w w, w ~ N(0, I), so the noise covariance is
# Σ_w² (Σ_w is a gain, not a covariance). x1, x2 zone temperatures, x3, x4 radiator/wall
# temperatures; u ∈ [15, 22] the supply air temperature. Safety: (x1, x2) ∈ [19.5, 20.5]² at
# steps 0..6 (6 transitions; the first letter is x0's label). Published: StocHy ≥ 0.99 (0.43 s),
# AMYTISS 0.99 (0.16 s), SReachTools 0.9978: the largest open-loop bound over the slice
# x3 = x4 = 20 of the initial states, 0.969 of that slice ≥ 0.8 (ARCH-COMP20); the open loop
# certifies 0.9979 and 0.992 there (docs/benchmarks.md):
#   certificate=openloop grid.cells=[400,400,1,1] grid.lo=[19.5,19.5,19.999999,19.999999]
#   grid.hi=[20.5,20.5,20.000001,20.000001] 'tracking.points=[[20,20,20,20]]'
#   tracking.slice=null
# The constant Q enters as E θ with E = I and θ0 = Q; Θ = {Q} here (δ1 = 0). Parametric version:
# the zone offsets Q1, Q2 unknown within ±0.1: system.theta_radius=[0.1,0.1,0,0].
# The interval MDP certifies 0.9913 at (20, 20, 33, 33) in about 1 min (docs/benchmarks.md):
#   certificate=imdp grid.cells=[60,60,9,9] grid.input_lo=[17.5] grid.input_hi=[20.5]
#   certificate.axis_orders=1 certificate.mean_quantum=0.01
# (grid.cells=[80,80,12,12]: 0.9934 in 4 min).
# (8 input levels where a safe controller uses them: 18.4 and 19.4 hold x1, x2 at 20).
# x3, x4 are not constrained but must be gridded: [31, 35]² holds their one-step means from the
# safe set (x3: 32.53–33.53, x4: 32.22–33.82) with ≥ 3.5σ to spare; leaving the grid counts as
# failure (sound, costs ≤ 5e-4 per step). The relation is an ellipsoid, D = diag(1, 1, 0.1, 0.1)
# in whitened coordinates: x3, x4 do not enter the output, so their rounding is weighted less
# (ε2 0.56 → 0.26 at the default grid; the ball leaves no safe cell at any affordable grid).
system:
  kind: linear
  name: bas4
  A: [[0.6682, 0.0, 0.02632, 0.0], [0.0, 0.6830, 0.0, 0.02096],
      [1.0005, 0.0, -0.000499, 0.0], [0.0, 0.8004, 0.0, 0.1996]]
  B: [[0.1320], [0.1402], [0.0], [0.0]]
  E: [[1.0, 0.0, 0.0, 0.0], [0.0, 1.0, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0], [0.0, 0.0, 0.0, 1.0]]
  C: [[1.0, 0.0, 0.0, 0.0], [0.0, 1.0, 0.0, 0.0]]
  # Σ_w² = diag(0.0774², 0.0774², 0.3872², 0.3098²)
  noise_cov: [[0.00599076, 0.0, 0.0, 0.0], [0.0, 0.00599076, 0.0, 0.0],
              [0.0, 0.0, 0.14992384, 0.0], [0.0, 0.0, 0.0, 0.09597604]]
  theta_lo: [3.3378, 2.9272, 13.0207, 10.4166]
  theta_hi: [3.3378, 2.9272, 13.0207, 10.4166]
  theta0: [3.3378, 2.9272, 13.0207, 10.4166]
  input_lo: [15.0]
  input_hi: [22.0]
spec:
  formula: "G[<=6] safe"
  regions:
    safe: {lo: [19.5, 19.5], hi: [20.5, 20.5]}
grid:
  lo: [19.5, 19.5, 31.0, 31.0]
  hi: [20.5, 20.5, 35.0, 35.0]
  cells: [50, 50, 20, 20]   # 10⁶ cells (issue 12 item 4: ~15 s end to end on 2 cores)
  inputs_per_axis: 8
abstraction:
  eps2: null   # κ < 1: the smallest ε2 with δ2 = 0
  relation_D: [[1.0, 0.0, 0.0, 0.0], [0.0, 1.0, 0.0, 0.0], [0.0, 0.0, 0.1, 0.0], [0.0, 0.0, 0.0, 0.1]]
solver:
  backend: conv
tracking:
  points: [[20.0, 20.0, 33.0, 33.0]]
  slice: {axes: [0, 1], at: [33.0, 33.0]}   # figures: the zone temperatures at x3 = x4 = 33
