# @package _global_
# Integrator chain, n = 5 (ARCH-COMP 2020 stochastic category, "IC"; SReachTools' chain of
# integrators): τ = 0.1, x_i⁺ = x_i + Σ_{j>i} τ^(j−i)/(j−i)!·x_j + τ^(n−i+1)/(n−i+1)!·u + w_i,
# w ~ N(0, 0.01 I) (0.01 is the covariance: σ = 0.1 per axis), u ∈ [−1, 1].
# Reach-avoid with a terminal time: x_0..x_4 ∈ [−10, 10]^5 and x_5 ∈ [−8, 8]^5 (the first letter
# is x0's label). Published: 0.9999 (SReachTools, open loop, a lower bound); the share of the
# (x1, x2) slice through x3 = x4 = x5 = 0 certified ≥ 0.8: 0.586.
# Non-parametric here (Θ = {θ0}, δ1 = 0). Parametric version: an unknown drift θ ∈ [−0.05, 0.05]
# on the last integrator (E = e_n): system.theta_radius=0.05.
# Default certificate: the interval MDP on a grid that covers x3, x4, x5 only on [−1.5, 1.5],
# where runs from the slice go in 5 steps (leaving the grid counts as failure), with mean
# boxes on a lattice of 1 % of a cell: 40·40·7·7·7 certifies 0.213 at x0 = 0 (22 s; cells
# 4.3σ wide in x3..x5); 40·40·11·11·11 0.973 at x0 and a slice share of 0.354 (96 s, 4.3 GB;
# 127 s with experiments/arch_comp.py's Monte Carlo check):
#   grid.cells=[40,40,11,11,11]
# Both stay below the published numbers: a 5-D grid fine enough costs more than 8 GB here
# (60·60·11·11·11, 4.8·10⁶ cells, about 10 GB by the 40² run's memory). SSR certifies 0
# (κ = ‖A‖ > 1, σ far below a cell):
#   certificate=ssr grid.cells=[16,16,16,16,16] grid.lo=[-10,-10,-10,-10,-10]
#   grid.hi=[10,10,10,10,10] abstraction.eps2=14
# The slice through 0, above SReachTools' share, by the open-loop bound (DESIGN §15): 0.592 ≥ 0.8
# in 10 s, 1 − 1.1·10⁻¹⁶ at x0 (cells are initial states only; one thin cell on x3…):
#   certificate=openloop grid.cells=[400,400,1,1,1] grid.lo=[-10,-10,-1e-6,-1e-6,-1e-6] grid.hi=[10,10,1e-6,1e-6,1e-6]
defaults:
  - override /certificate: imdp   # SSR certifies 0 here (see the header); best runs both

certificate:
  mean_quantum: 0.01   # rows share their factors (sound, DESIGN §10)

system:
  kind: linear
  name: integrator5
  A: [[1.0, 0.1, 0.005000000000000001, 0.0001666666666666667, 4.166666666666666e-06], [0.0, 1.0, 0.1, 0.005000000000000001, 0.0001666666666666667], [0.0, 0.0, 1.0, 0.1, 0.005000000000000001], [0.0, 0.0, 0.0, 1.0, 0.1], [0.0, 0.0, 0.0, 0.0, 1.0]]
  B: [[8.333333333333323e-08], [4.166666666666666e-06], [0.0001666666666666667], [0.005000000000000001], [0.1]]
  E: [[0.0], [0.0], [0.0], [0.0], [1.0]]
  noise_cov: [[0.01, 0.0, 0.0, 0.0, 0.0], [0.0, 0.01, 0.0, 0.0, 0.0], [0.0, 0.0, 0.01, 0.0, 0.0], [0.0, 0.0, 0.0, 0.01, 0.0], [0.0, 0.0, 0.0, 0.0, 0.01]]
  theta_lo: [0.0]
  theta_hi: [0.0]
  theta0: [0.0]
  input_lo: [-1.0]
  input_hi: [1.0]
spec:
  formula: "G[<=4] safe & X[5] target"
  regions:
    safe: {lo: [-10.0, -10.0, -10.0, -10.0, -10.0], hi: [10.0, 10.0, 10.0, 10.0, 10.0]}
    target: {lo: [-8.0, -8.0, -8.0, -8.0, -8.0], hi: [8.0, 8.0, 8.0, 8.0, 8.0]}
grid:
  lo: [-10.0, -10.0, -1.5, -1.5, -1.5]
  hi: [10.0, 10.0, 1.5, 1.5, 1.5]
  cells: [40, 40, 7, 7, 7]
  inputs_per_axis: 5
abstraction:
  # SSR/best only: just above this grid's rounding error r (refused below); SSR gives 0
  eps2: 2.6
solver:
  backend: conv
tracking:
  points: [[0.0, 0.0, 0.0, 0.0, 0.0]]
