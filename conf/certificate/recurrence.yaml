# G a & G F b under a bounded noise, almost surely (DESIGN §14): 1 on the cells W, 0 elsewhere
method: recurrence
