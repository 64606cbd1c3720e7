# @package _global_
# Anaesthesia delivery, 3-D (ARCH-COMP 2019 stochastic category; a three-compartment
# pharmacokinetic model of propofol): x⁺ = A x + θ·B u + w, w ~ N(0, 10⁻³ I) (10⁻³ is the
# covariance: σ = 0.0316), u ∈ [0, 7]. Safety: x ∈ [1, 6] × [0, 10] × [0, 10] at steps 0..10
# (10 transitions; the first letter is x0's label). Published: StocHy ≥ 0.994 (85.8 s), AMYTISS
# 0.99982 (2.3 s), SReachTools 0.9999.
# The registered model `anaesthesia` (ssr_torch.models) scales B by θ; Θ = {1} here (δ1 = 0).
# Parametric version: θ ∈ [0.8, 1.2]: system.theta_radius=0.2.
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
  cells: [100, 100, 100]
  inputs_per_axis: 8
abstraction:
  eps2: 0.2
solver:
  backend: conv
tracking:
  points: [[4.0, 5.0, 5.0]]
  slice: {axes: [0, 1], at: [5.0]}   # figures: x1, x2 at x3 = 5
