# @package _global_
# Anaesthesia delivery, 3-D, the ARCH-COMP19 reading as SReachTools poses it (ARCH-COMP20,
# sreachtools/ARCH2020 code/automatedAnesthesiaDelivery3D.m): the "input uncertainty" enters
# through the input matrix, x⁺ = A x + B (u + v), v ~ N(0, 5) (5 a variance), u ∈ [0, 7], so
# the noise B v has the rank-1 covariance 5 B Bᵀ (σ = 0.042 on x1, 4.5·10⁻⁴ on x2, 2.2·10⁻⁵ on
# x3). Safety: x ∈ [1, 6] × [0, 10] × [0, 10] at steps 0..10 (Tube('viability', safe, 10)).
# Published: SReachTools 0.9999 (the largest open-loop lower bound over the safe set) and
# 0.704 of the safe set certified ≥ 0.99 (the volume of its polytope, 7.9 s); StocHy and the
# 2019 report's other tools read the noise otherwise (conf/system/anaesthesia.yaml: the 2025
# "fully automated" variant, 10⁻³ I).
# A singular noise is never gridded: certificate=openloop (DESIGN §15) with the plant given by
# its gain (system.noise_gain = B, system.noise_cov = [[5]]); SSR and the interval MDP refuse
# it. The cells are initial states only: the safe box itself.
defaults:
  - override /certificate: openloop

system:
  kind: linear
  name: anaesthesia_input_noise
  A: [[0.8192, 0.03412, 0.01265], [0.01646, 0.9822, 0.0001], [0.0009, 0.00002, 0.9989]]
  B: [[0.01883], [0.0002], [0.00001]]
  E: [[0.0], [0.0], [0.0]]
  noise_cov: [[5.0]]
  noise_gain: [[0.01883], [0.0002], [0.00001]]
  theta_lo: [0.0]
  theta_hi: [0.0]
  theta0: [0.0]
  input_lo: [0.0]
  input_hi: [7.0]
spec:
  formula: "G[<=10] safe"
  regions:
    safe: {lo: [1.0, 0.0, 0.0], hi: [6.0, 10.0, 10.0]}
grid:
  lo: [1.0, 0.0, 0.0]
  hi: [6.0, 10.0, 10.0]
  cells: [50, 100, 100]
tracking:
  points: [[4.0, 5.0, 5.0]]
  slice: {axes: [0, 1], at: [5.0]}
