# @package _global_
# Controlled Van der Pol oscillator, ARCH-COMP's Gaussian reading (ArchCompStochasticModels.jl
# `controlled_gaussian_van_der_pol`, the definition followed here; first posed in the 2020
# report):
#   x1⁺ = x1 + τ x2 + w1,   x2⁺ = x2 + τ(θ(1 − x1²) x2 − x1) + u + w2,   τ = 0.1, θ = 1,
#   w ~ N(0, 0.2 I) (0.2 is the variance: σ = 0.447), infinite-horizon reach-avoid a U b with
#   a = [−5, 5]², b = [−1.2, −0.9] × [−2.9, −2.0].
# Definition choices: ArchComp leaves U = R; u ∈ [−1, 1] is IntervalMDPAbstractions.jl's and
# SySCoRe's. ArchComp's grid-free X is read as a (mass leaving it fails). IntervalMDPAbstractions
# uses X = [−4, 4]² and SySCoRe's target [−1.4, −0.7] × [−2.9, −2]; IMPaCT 2025's `VP.cpp`
# is uncontrolled (σ² = 0.04). The 2020 uniform-noise variant (radius 0.02, the Büchi
# specification G a ∧ G F b) is conf/system/vanderpol_2020.yaml (certificate=recurrence).
# This controlled form with the 2020 uniform noise instead (ArchComp's 2020 controlled model
# multiplies the noise by u, x2⁺ = … + u w, and leaves U unbounded: not posed):
#   system.noise_cov=null system.noise_radius=[0.02,0.02] grid.cells=[400,400]
# (1 − 8.5·10⁻¹¹ at x0, mean 0.968, 71 sweeps, 42 s with the check; on 100² the cells'
# one-step means spread wider than the noise and only b is certified, with a warning).
# No certified value is published.
# Default: the IMDP on 100² (0.488 at x0 = (−1, 1), 53 s, 610 sweeps; exact mean boxes,
# certificate.mean_quantum=0: 0.619 in 302 s). The finer row of experiments/arch_comp.py:
#   grid.cells=[200,200] certificate.mean_quantum=0.5    (0.836 at x0, 374 s, 691 sweeps)
# The far side of the oscillator reaches b only after many steps: hundreds of sweeps.
# The registered model is the paper's `vanderpol` (θ scales the damping); parametric version
# θ ∈ [0.7, 1.3] as in the paper: system.theta_radius=0.3. conf/system/vanderpol.yaml is the
# paper's case study (X = [−3, 3]², target [2, 3] × [−1, 1]).
defaults:
  - override /certificate: imdp

certificate:
  mean_quantum: 0.25   # mean boxes on a lattice of ¼ cell (sound; rows share their factors)

system:
  kind: model
  name: vanderpol_arch
  model: vanderpol
  params: {tau: 0.1}
  noise_cov: [[0.2, 0.0], [0.0, 0.2]]
  theta_lo: [1.0]
  theta_hi: [1.0]
  theta0: [1.0]
  input_lo: [-1.0]
  input_hi: [1.0]
spec:
  formula: "a U b"
  regions:
    a: {lo: [-5.0, -5.0], hi: [5.0, 5.0]}
    b: {lo: [-1.2, -2.9], hi: [-0.9, -2.0]}
grid:
  lo: [-5.0, -5.0]
  hi: [5.0, 5.0]
  cells: [100, 100]   # cells 0.1 wide, b 3 × 9 cells (200² with mean_quantum=0.5: see above)
  inputs_per_axis: 11
abstraction:
  eps2: 0.15   # SSR/best only: just above the default grid's rounding error 0.141 (refused below)
  delta1_mode: cell
solver:
  backend: conv
tracking:
  points: [[-1.0, 1.0]]
