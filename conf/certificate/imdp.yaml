# An interval MDP: transition bounds per cell pair, robust value iteration (DESIGN §10)
method: imdp
