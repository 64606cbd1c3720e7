# @package _global_
# Package delivery (ARCH-COMP stochastic category, 2025 scripts; ArchCompStochasticModels.jl
# `package_delivery.jl`, the definition followed here):
#   x⁺ = diag(0.9, 0.8) x + 1.4 u + θ + w,   w ~ N(0, 0.2 I) (0.2 is the variance: σ = 0.447),
#   X = [−6, 6]², u ∈ [−1, 1]², specification F(p1 ∧ (¬p2 U p3)): pick a parcel up at
#   p1 = [5, 6] × [−1, 1] and deliver it to p3 = [−4, −2] × [−4, −3]; crossing
#   p2 = [0, 1] × [−5, 1] on the way loses it (pick up again at p1).
# Definition choices: ArchComp leaves U = R²; the bounded U = [−1, 1]² is IMPaCT's and
# SySCoRe's (their `PD_target_p1.cpp`, `Tutorials/PackageDelivery.m`). IMPaCT 2025 uses σ² = 0.02
# (system.noise_cov=[[0.02,0],[0,0.02]]); SySCoRe A = 0.9 I, B = I, B_w = √0.2 I. Mass that
# leaves X counts as failure. No initial state is published; tracking.points reports
# (−4, 4), a corner away from all three regions. No certified value is published.
# θ is an unknown constant drift (E = I), 0 here; parametric version θ ∈ [−0.05, 0.05]²:
# system.theta_radius=0.05.
defaults:
  - override /certificate: imdp   # SSR: see abstraction.eps2

system:
  kind: linear
  name: package_delivery
  A: [[0.9, 0.0], [0.0, 0.8]]
  B: [[1.4, 0.0], [0.0, 1.4]]
  E: [[1.0, 0.0], [0.0, 1.0]]
  noise_cov: [[0.2, 0.0], [0.0, 0.2]]
  theta_lo: [0.0, 0.0]
  theta_hi: [0.0, 0.0]
  theta0: [0.0, 0.0]
  input_lo: [-1.0, -1.0]
  input_hi: [1.0, 1.0]
spec:
  formula: "F(p1 & (!p2 U p3))"
  regions:
    p1: {lo: [5.0, -1.0], hi: [6.0, 1.0]}
    p2: {lo: [0.0, -5.0], hi: [1.0, 1.0]}
    p3: {lo: [-4.0, -4.0], hi: [-2.0, -3.0]}
grid:
  lo: [-6.0, -6.0]
  hi: [6.0, 6.0]
  cells: [48, 48]   # cells 0.25 wide (IMPaCT's grid step is 0.5)
  inputs_per_axis: 5
abstraction:
  eps2: 0.36   # SSR/best only: just above the default grid's rounding error 0.354 (refused below)
solver:
  backend: conv
tracking:
  points: [[-4.0, 4.0]]
