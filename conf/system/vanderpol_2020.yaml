# @package _global_
# Van der Pol of ARCH-COMP 2020 (stochastic category; ArchCompStochasticModels.jl
# `van_der_pol.jl`, the uncontrolled variant): x1⁺ = x1 + τ x2 + w1,
# x2⁺ = x2 + τ((1 − x1²) x2 − x1) + w2, τ = 0.1, w uniform on [−0.02, 0.02]², the Büchi
# specification G a ∧ G F b with a = [−5, 5]², b = [−1.2, −0.9] × [−2.9, −2.0].
# Definition choices: the registered `vanderpol` model with θ = 1 (its damping; a parametric
# version: system.theta_lo=[0.99] system.theta_hi=[1.01], W 28 % of a; ±0.02 leaves W empty)
# and no input (u ∈ [0, 0], one level);
# X = a (mass that leaves a fails). AMYTISS 2020 used τ = 0.05. No certified value is
# published. The certificate is qualitative (DESIGN §14): P = 1 on the cells W, 0 elsewhere;
# cells must be small against the noise (the certain-support box (m̄ − r, m̲ + r) of a cell is
# empty once its mean box is wider than 2r = 0.04): 1000² certifies W on 62 % of a.
defaults:
  - override /certificate: recurrence

system:
  kind: model
  name: vanderpol_2020
  model: vanderpol
  params: {tau: 0.1}
  noise_cov: null
  noise_radius: [0.02, 0.02]
  theta_lo: [1.0]
  theta_hi: [1.0]
  theta0: [1.0]
  input_lo: [0.0]
  input_hi: [0.0]
spec:
  formula: "G a & G F b"
  regions:
    a: {lo: [-5.0, -5.0], hi: [5.0, 5.0]}
    b: {lo: [-1.2, -2.9], hi: [-0.9, -2.0]}
grid:
  lo: [-5.0, -5.0]
  hi: [5.0, 5.0]
  cells: [1000, 1000]
  inputs_per_axis: 1
tracking:
  points: [[-1.0, 1.0], [0.0, 0.0], [2.0, 0.0], [4.0, 4.0]]
