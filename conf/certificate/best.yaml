# Both certificates; from each initial cell the one whose bound is higher (DESIGN §10)
method: best
