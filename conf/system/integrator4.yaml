# @package _global_
# Integrator chain, n = 4 (ARCH-COMP 2020 stochastic category, "IC"; SReachTools' chain of
# integrators): τ = 0.1, x_i⁺ = x_i + Σ_{j>i} τ^(j−i)/(j−i)!·x_j + τ^(n−i+1)/(n−i+1)!·u + w_i,
# w ~ N(0, 0.01 I) (0.01 is the covariance: σ = 0.1 per axis), u ∈ [−1, 1].
# Reach-avoid with a terminal time: x_0..x_4 ∈ [−10, 10]^4 and x_5 ∈ [−8, 8]^4 (the first letter
# is x0's label). Published: 0.9999 for every n (SReachTools, open loop, a lower bound).
# Non-parametric here (Θ = {θ0}, δ1 = 0). Parametric version: an unknown drift θ ∈ [−0.05, 0.05]
# on the last integrator (E = e_n): system.theta_radius=0.05.
# Default certificate: the interval MDP (certificate=imdp) on 16⁴, which certifies
# 1 − 10⁻⁸ at x0 = 0. SSR certifies 0 at every grid that fits (κ = ‖A‖ > 1 and σ = 0.1 is far
# below a cell: δ2 = 1 per step at 32⁴ with ε2 = 1.3, its row in docs/benchmarks.md):
#   certificate=ssr grid.cells=[32,32,32,32] abstraction.eps2=1.3
# The field's metric (the share of the (x1, x2) slice through x3 = x4 = 0 certified ≥ 0.8,
# SReachTools 0.587): 0.519 in 2 min, 6.7 GB with a grid that covers x3, x4 only where runs
# from the slice go in 5 steps (leaving it counts as failure), puts 0 inside a cell, and mean
# boxes widened by 1 % of a cell so that rows share their factors:
#   grid.cells=[130,130,15,15] grid.lo=[-10,-10,-1.5,-1.5] grid.hi=[10,10,1.5,1.5]
#   certificate.mean_quantum=0.01
# The slice through 0, above SReachTools' share, by the open-loop bound (DESIGN §15): 0.592 ≥ 0.8
# in 10 s, 1 − 1.1·10⁻¹⁶ at x0 (cells are initial states only; one thin cell on x3…):
#   certificate=openloop grid.cells=[400,400,1,1] grid.lo=[-10,-10,-1e-6,-1e-6] grid.hi=[10,10,1e-6,1e-6]
defaults:
  - override /certificate: imdp   # SSR certifies 0 here (see the header); best runs both

system:
  kind: linear
  name: integrator4
  A: [[1.0, 0.1, 0.005000000000000001, 0.00016666666666666672], [0.0, 1.0, 0.1, 0.005000000000000001], [0.0, 0.0, 1.0, 0.1], [0.0, 0.0, 0.0, 1.0]]
  B: [[4.166666666666668e-06], [0.00016666666666666672], [0.005000000000000001], [0.1]]
  E: [[0.0], [0.0], [0.0], [1.0]]
  noise_cov: [[0.01, 0.0, 0.0, 0.0], [0.0, 0.01, 0.0, 0.0], [0.0, 0.0, 0.01, 0.0], [0.0, 0.0, 0.0, 0.01]]
  theta_lo: [0.0]
  theta_hi: [0.0]
  theta0: [0.0]
  input_lo: [-1.0]
  input_hi: [1.0]
spec:
  formula: "G[<=4] safe & X[5] target"
  regions:
    safe: {lo: [-10.0, -10.0, -10.0, -10.0], hi: [10.0, 10.0, 10.0, 10.0]}
    target: {lo: [-8.0, -8.0, -8.0, -8.0], hi: [8.0, 8.0, 8.0, 8.0]}
grid:
  lo: [-10.0, -10.0, -10.0, -10.0]
  hi: [10.0, 10.0, 10.0, 10.0]
  # the IMDP's grid, cells 12.5σ wide (18⁴: mean 0.046 instead of 0.018 in 1.5× the time;
  # coarser, the cells are too wide: 14⁴ 0.0002 at x0, 10⁴ 4·10⁻⁵)
  cells: [16, 16, 16, 16]
  inputs_per_axis: 5
abstraction:
  # SSR/best only: κ = ‖A‖ > 1, so δ2 = 0 is out of reach; ε2 just above the rounding error
  # r + r_s of this grid (2.5 in y, conv s = 1; refused below), which minimises
  # δ2 = tv(κ(r + r_s)) (here ≈ 1: SSR gives 0)
  eps2: 2.51
solver:
  backend: conv
tracking:
  points: [[0.0, 0.0, 0.0, 0.0]]
