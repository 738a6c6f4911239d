"""The simulated couch: the plant core and its compiled kernels, the mechanics of each couch
kind, the trajectory generator and PID of its internal controller, its parameters, the plant
nodes and the identification tools (chirp, fit)."""
