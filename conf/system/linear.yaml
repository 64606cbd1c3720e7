# @package _global_
# Linear case study of the paper (Sec. V-A, Fig. 1): x⁺ = Ax + Bu + θ + w, y = x.
system:
  kind: linear
  name: linear
  A: [[0.9, 0.0], [0.0, 0.9]]
  B: [[0.7, 0.0], [0.0, 0.7]]
  noise_cov: [[0.5, 0.0], [0.0, 0.5]]
  theta_lo: [-0.09, -0.09]
  theta_hi: [0.09, 0.09]
  theta0: [0.0, 0.0]
  input_lo: [-1.0, -1.0]
  input_hi: [1.0, 1.0]
spec:
  formula: "!p2 U p1"
  regions:
    p1: {lo: [4.0, -4.0], hi: [10.0, 0.0]}
    p2: {lo: [4.0, 0.0], hi: [10.0, 4.0]}
grid:
  lo: [-10.0, -10.0]
  hi: [10.0, 10.0]
  cells: [150, 150]
  inputs_per_axis: 3
abstraction:
  eps2: null   # null: the smallest ε2 with δ2 = 0
tracking:
  points: [[6.0, -6.0], [0.0, 0.0]]   # initial states whose bound result.json reports
