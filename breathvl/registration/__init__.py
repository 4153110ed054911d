"""Registration: depth rendering at candidate poses, the FAM cost, the optimizers."""
