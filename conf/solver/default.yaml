# @package solver
backend: exact      # exact | dense | conv
tol: 1.0e-6         # stop when max |V_{l+1} - V_l| < tol
max_iter: 10000
device: cpu         # cpu | cuda | cuda:1 ...
dtype: float64      # float64 | float32
window_mass: 1.0e-9 # exact backend: probability mass per row the window may drop (sound)
snap: 1             # conv backend: snapping order s (means rounded to the lattice h/s)
conv_method: auto   # conv backend: auto | fft | direct (1-D correlations)
memory_budget: null # e.g. 4GiB: inputs are processed in chunks that fit; null: no limit
progress: null      # progress bar: null = when stderr is a terminal
threads: null       # torch threads; null: torch's default, or cores // jobs in parallel sweeps
limits: true        # result.json "limits": mean bound with δ = 0 and with ε = 0 (not certificates)
