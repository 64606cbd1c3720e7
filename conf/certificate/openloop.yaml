# Timed atoms of a linear Gaussian plant, open loop (DESIGN §15): per initial cell an input
# sequence and Boole's bound 1 − Σ_rows sup Φ(…), for every point of the cell and every θ ∈ Θ
method: openloop
