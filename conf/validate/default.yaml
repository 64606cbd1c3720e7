# @package validate
enabled: false        # run the Monte Carlo check of the certificate after synthesis
horizon: 30           # H: P(accept within H steps) is compared with the H-step bound V_H
random_thetas: 4      # random interior θ, in addition to the vertices of Θ
thetas: null          # extra θ to test, e.g. [[0.05,0.05]] (outside Θ needs allow_outside)
allow_outside: false  # θ outside Θ: simulated and reported as outside the certificate
cells: 20             # initial cells with a positive bound, per θ
trajectories: 500     # closed loops per cell and θ
alpha: 0.01           # overall confidence 1 − α, Bonferroni over all checks
seed: 0
plot_trajectories: 20 # closed loops drawn in trajectories.png and run.rrd
