"""Monte Carlo evaluation of the filters against the truth and the batch optimum."""
