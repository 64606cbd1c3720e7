# Sub-simulation relations: the paper's certificate (DESIGN §3–§6)
method: ssr
