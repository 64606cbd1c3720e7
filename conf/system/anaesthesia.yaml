# @package _global_
# Anaesthesia delivery, 3-D (ARCH-COMP 2019 stochastic category; a three-compartment
# pharmacokinetic model of propofol): x⁺ = A x + θ·B u + w, w ~ N(0, 10⁻³ I) (10⁻³ is the
# covariance: σ = 0.0316), u ∈ [0, 7]. Safety: x ∈ [1, 6] × [0, 10] × [0, 10] at steps 0..10
# (10 transitions; the first letter is x0's label). Published: StocHy ≥ 0.994 (85.8 s), AMYTISS
# 0.99982 (2.3 s), SReachTools 0.9999.
# The registered model `anaesthesia` (ssr_torch.models) scales B by θ; Θ = {1} here (δ1 = 0).
# Parametric version: θ ∈ [0.8, 1.2]: system.theta_radius=0.2.
# Default certificate: the interval MDP (certificate=imdp) on 20³, which certifies 0.992
# at x0 = (4, 5, 5) in 11 s (the axis backup of the bounded specification, DESIGN §10, §12;
# it was 0.680 with the iterated product backup); grid.cells=[30,30,30]: 1 − 2·10⁻¹¹ at x0
# in 108 s on one thread (experiments/arch_comp.py's IMDP row). SSR certifies 0 at every grid
# that fits: σ = 0.0316 is below a cell (δ2 = 0.98 per step at 100³, ε2 = 0.2), and at 100³
# the run takes > 5 min, most of it the sound per-cell interval bounds of the registered
# model (kind: model):
#   certificate=ssr grid.cells=[100,100,100] abstraction.eps2=0.2
defaults:
  - override /certificate: imdp   # SSR certifies 0 here (see the header); best runs both

system:
  kind: model
  name: anaesthesia
  model: anaesthesia
  params: null
  noise_cov: [[0.001, 0.0, 0.0], [0.0, 0.001, 0.0], [0.0, 0.0, 0.001]]
  theta_lo: [1.0]
  theta_hi: [1.0]
  theta0: [1.0]
  input_lo: [0.0]
  input_hi: [7.0]
spec:
  formula: "G[<=10] safe"
  regions:
    safe: {lo: [1.0, 0.0, 0.0], hi: [6.0, 10.0, 10.0]}
grid:
  lo: [1.0, 0.0, 0.0]
  hi: [6.0, 10.0, 10.0]
  cells: [20, 20, 20]   # the IMDP's grid (12³: 0.071 at most; SSR: see the header)
  inputs_per_axis: 8
abstraction:
  eps2: 0.76     # SSR/best only: just above this grid's rounding error 0.75 (refused below)
solver:
  backend: conv
tracking:
  points: [[4.0, 5.0, 5.0]]
  slice: {axes: [0, 1], at: [5.0]}   # figures: x1, x2 at x3 = 5
