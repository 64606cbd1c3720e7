# @package _global_
# Van der Pol case study of the paper (Sec. V-B, Figs. 2-3):
#   x1⁺ = x1 + τ x2 + w1,  x2⁺ = x2 + (−x1 + θ(1 − x1²) x2) τ + u + w2,  y = x.
system:
  kind: model
  name: vanderpol
  model: vanderpol
  params: {tau: 0.1}
  noise_cov: [[0.2, 0.0], [0.0, 0.2]]
  theta_lo: [0.7]
  theta_hi: [1.3]
  theta0: [1.0]
  input_lo: [-1.0]
  input_hi: [1.0]
spec:
  formula: "p1 U p2"
  regions:
    p1: {lo: [-3.0, -3.0], hi: [3.0, 3.0]}
    p2: {lo: [2.0, -1.0], hi: [3.0, 1.0]}
grid:
  lo: [-3.0, -3.0]
  hi: [3.0, 3.0]
  cells: [600, 600]
  inputs_per_axis: 5
abstraction:
  eps2: 0.1
  delta1_mode: cell   # cell: sound sup over each cell's relation ball; pointwise: centre only
solver:
  backend: conv
tracking:
  points: [[-1.0, 1.0]]   # initial states whose bound result.json reports
