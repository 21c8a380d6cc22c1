"""The training side of a Gaussian-path model beyond the paper's CFM loss: the distribution of training times and
the loss weighting (:mod:`gf.training.time_sampling`)."""
