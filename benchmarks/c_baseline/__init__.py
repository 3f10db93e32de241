"""Hand-written C of the torsional bench loop (the simulator's limit), and its driver."""
