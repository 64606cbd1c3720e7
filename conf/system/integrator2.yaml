# @package _global_
# Integrator chain, n = 2 (ARCH-COMP 2020 stochastic category, "IC"; SReachTools' chain of
# integrators): τ = 0.1, x_i⁺ = x_i + Σ_{j>i} τ^(j−i)/(j−i)!·x_j + τ^(n−i+1)/(n−i+1)!·u + w_i,
# w ~ N(0, 0.01 I) (0.01 is the covariance: σ = 0.1 per axis), u ∈ [−1, 1].
# Reach-avoid with a terminal time: x_0..x_4 ∈ [−10, 10]^2 and x_5 ∈ [−8, 8]^2 (the first letter
# is x0's label). Published: 0.9999 for every n (SReachTools, open loop, a lower bound).
# Non-parametric here (Θ = {θ0}, δ1 = 0). Parametric version: an unknown drift θ ∈ [−0.05, 0.05]
# on the last integrator (E = e_n): system.theta_radius=0.05.
# Default certificate: the interval MDP (certificate=imdp) on 100², which certifies
# 1 − 10⁻¹¹ at x0 = 0. SSR certifies 0 at any grid that runs in seconds: κ = ‖A‖ > 1 and
# σ = 0.1 is below a cell, so δ2 ≥ tv(κ(r + r_s)) per step (0.54 at 200², ε2 = 0.15, the
# smallest ε2 accepted there); its benchmark row needs 1000² with s = 3 (docs/benchmarks.md):
#   certificate=ssr grid.cells=[1000,1000] solver.snap=3 abstraction.eps2=0.02
# The slice through 0, above SReachTools' share, by the open-loop bound (DESIGN §15): 0.635 ≥ 0.8
# in 10 s, 1 − 1.1·10⁻¹⁶ at x0 (cells are initial states only; one thin cell on x3…):
#   certificate=openloop grid.cells=[400,400] grid.lo=[-10,-10] grid.hi=[10,10]
defaults:
  - override /certificate: imdp   # SSR certifies 0 here (see the header); best runs both

system:
  kind: linear
  name: integrator2
  A: [[1.0, 0.1], [0.0, 1.0]]
  B: [[0.005000000000000001], [0.1]]
  E: [[0.0], [1.0]]
  noise_cov: [[0.01, 0.0], [0.0, 0.01]]
  theta_lo: [0.0]
  theta_hi: [0.0]
  theta0: [0.0]
  input_lo: [-1.0]
  input_hi: [1.0]
spec:
  formula: "G[<=4] safe & X[5] target"
  regions:
    safe: {lo: [-10.0, -10.0], hi: [10.0, 10.0]}
    target: {lo: [-8.0, -8.0], hi: [8.0, 8.0]}
grid:
  lo: [-10.0, -10.0]
  hi: [10.0, 10.0]
  cells: [100, 100]   # the IMDP's grid, cells 2σ wide (200²: mean 0.624, not 0.586, in 5× the time)
  inputs_per_axis: 5
abstraction:
  # SSR/best only: κ = ‖A‖ > 1, so δ2 = 0 is out of reach; ε2 just above the rounding error
  # r + r_s of this grid (0.283 in y, conv s = 1; refused below), which minimises
  # δ2 = tv(κ(r + r_s)) (here 0.86 per step: SSR gives 0)
  eps2: 0.29
solver:
  backend: conv
tracking:
  points: [[0.0, 0.0]]
