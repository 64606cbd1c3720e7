# @package _global_
# Patrol robot (ARCH-COMP stochastic category, 2025 scripts; the "reduced" robot of
# ArchCompStochasticModels.jl `patrol_robot.jl`, the definition followed here):
#   x⁺ = x + θ u1 (cos u2, sin u2) + w,   w ~ N(0, 0.75 I) (0.75 is the variance: σ = 0.866),
#   θ = 10 (the control strength), u ∈ [−1, 1]² (u1 a speed, u2 a heading in radians),
#   X = [−10, 10]², target [5, 7]², avoid [−2, 2]²; infinite-horizon reach-avoid
#   `!avoid U target` (reach: spec.formula="F target").
# Definition choices: ArchComp's reach-avoid passes (target, avoid) to a constructor whose
# arguments are (avoid, target); we read the evident intent (reach the target, avoid the
# centre). IntervalMDPAbstractions.jl poses the same robot with 40² cells, 21² inputs and a
# horizon of 10; IMPaCT 2025 (`PR_minimal.cpp`) uses θ = 2, target [5, 8]², avoid [−1.5, 1.5]²
# and σ² = 0.75: `system.theta0=[2] system.theta_lo=[2] system.theta_hi=[2]` and the regions
# as overrides. Mass that leaves X counts as failure. No certified value is published.
# Parametric version: the control strength unknown in [9, 11]: system.theta_radius=1.
# The input enters through cos/sin, so the IMDP's mean boxes come from interval arithmetic
# over each cell (the state enters additively: exact up to rounding).
defaults:
  - override /certificate: imdp

system:
  kind: model
  name: patrol_robot
  model: patrol_robot
  params: null
  noise_cov: [[0.75, 0.0], [0.0, 0.75]]
  theta_lo: [10.0]
  theta_hi: [10.0]
  theta0: [10.0]
  input_lo: [-1.0, -1.0]
  input_hi: [1.0, 1.0]
spec:
  formula: "!avoid U target"
  regions:
    target: {lo: [5.0, 5.0], hi: [7.0, 7.0]}
    avoid: {lo: [-2.0, -2.0], hi: [2.0, 2.0]}
grid:
  lo: [-10.0, -10.0]
  hi: [10.0, 10.0]
  cells: [40, 40]   # IntervalMDPAbstractions.jl's grid (cells 0.5 wide, σ = 0.866)
  inputs_per_axis: 21
abstraction:
  eps2: 0.75   # SSR/best only: just above this grid's rounding error 0.707 (refused below)
solver:
  backend: conv
tracking:
  points: [[-6.0, -6.0]]
