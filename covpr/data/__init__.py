"""Reading datasets (through :mod:`covpr_sim.records` only), ground truth from poses, image caches."""
