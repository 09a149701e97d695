"""The pipeline (layer 5): experiments on the models.

:mod:`~pdgp.experiments.protocol` (``pdgp reproduce``: the paper's protocol, its configuration and
the results schema), :mod:`~pdgp.experiments.evaluation` (accuracy and physical-consistency
metrics), :mod:`~pdgp.experiments.control` (feedback-linearisation control in simulation) and
:mod:`~pdgp.experiments.report` (the results' tables and figures).
"""
