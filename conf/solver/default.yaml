# @package solver
backend: exact      # exact | dense
tol: 1.0e-6         # stop when max |V_{l+1} - V_l| < tol
max_iter: 10000
device: cpu         # cpu | cuda | cuda:1 ...
dtype: float64      # float64 | float32
window_mass: 1.0e-9 # exact backend: probability mass per row the window may drop (sound)
