"""Deep Lagrangian Networks (Lutter et al. 2019): :mod:`~pdgp.models.delan.net` (the networks, in
JAX) and :mod:`~pdgp.models.delan.estimator` (``DeLaN``: training, read-outs, the file format)."""
