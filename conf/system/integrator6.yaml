# @package _global_
# Integrator chain, n = 6 (ARCH-COMP 2020 stochastic category, "IC"; SReachTools' chain of
# integrators): τ = 0.1, x_i⁺ = x_i + Σ_{j>i} τ^(j−i)/(j−i)!·x_j + τ^(n−i+1)/(n−i+1)!·u + w_i,
# w ~ N(0, 0.01 I) (0.01 is the covariance: σ = 0.1 per axis), u ∈ [−1, 1].
# Reach-avoid with a terminal time: x_0..x_4 ∈ [−10, 10]^6 and x_5 ∈ [−8, 8]^6 (the first letter
# is x0's label). Published: 0.9999 (SReachTools, open loop, a lower bound; 12.0 s at n = 7).
# A and B hold the floats nearest to τ^k/k!. Non-parametric here (Θ = {θ0}, δ1 = 0).
# Parametric version: an unknown drift θ ∈ [−0.05, 0.05] on the last integrator (E = e_n):
# system.theta_radius=0.05.
# Default certificate: the open-loop chance bound (certificate=openloop, DESIGN §15), on the
# (x1, x2) slice through 0 of the other coordinates: the cells are 400² over x1, x2 and one
# cell [−10⁻⁶, 10⁻⁶] on each other axis, which holds the slice (the bound is for every point
# of a cell; nothing is gridded after x0). A grid of the whole 6-D box is out of reach of
# the interval MDP and SSR (ic5 needs 2·10⁶ cells for 0.354 of the slice), so this config
# has no other certificate.
defaults:
  - override /certificate: openloop

system:
  kind: linear
  name: integrator6
  A: [[1.0, 0.1, 0.005, 0.00016666666666666666, 4.166666666666667e-06, 8.333333333333334e-08], [0.0, 1.0, 0.1, 0.005, 0.00016666666666666666, 4.166666666666667e-06], [0.0, 0.0, 1.0, 0.1, 0.005, 0.00016666666666666666], [0.0, 0.0, 0.0, 1.0, 0.1, 0.005], [0.0, 0.0, 0.0, 0.0, 1.0, 0.1], [0.0, 0.0, 0.0, 0.0, 0.0, 1.0]]
  B: [[1.388888888888889e-09], [8.333333333333334e-08], [4.166666666666667e-06], [0.00016666666666666666], [0.005], [0.1]]
  E: [[0.0], [0.0], [0.0], [0.0], [0.0], [1.0]]
  noise_cov: [[0.01, 0.0, 0.0, 0.0, 0.0, 0.0], [0.0, 0.01, 0.0, 0.0, 0.0, 0.0], [0.0, 0.0, 0.01, 0.0, 0.0, 0.0], [0.0, 0.0, 0.0, 0.01, 0.0, 0.0], [0.0, 0.0, 0.0, 0.0, 0.01, 0.0], [0.0, 0.0, 0.0, 0.0, 0.0, 0.01]]
  theta_lo: [0.0]
  theta_hi: [0.0]
  theta0: [0.0]
  input_lo: [-1.0]
  input_hi: [1.0]
spec:
  formula: "G[<=4] safe & X[5] target"
  regions:
    safe: {lo: [-10.0, -10.0, -10.0, -10.0, -10.0, -10.0], hi: [10.0, 10.0, 10.0, 10.0, 10.0, 10.0]}
    target: {lo: [-8.0, -8.0, -8.0, -8.0, -8.0, -8.0], hi: [8.0, 8.0, 8.0, 8.0, 8.0, 8.0]}
grid:
  lo: [-10.0, -10.0, -1e-06, -1e-06, -1e-06, -1e-06]
  hi: [10.0, 10.0, 1e-06, 1e-06, 1e-06, 1e-06]
  cells: [400, 400, 1, 1, 1, 1]
  inputs_per_axis: 5
tracking:
  points: [[0.0, 0.0, 0.0, 0.0, 0.0, 0.0]]
