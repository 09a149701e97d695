"""pdgp.load_model: one reader for every model kind, chosen by the file header's ``format``.

The top of the model layer: it imports each kind's reader (the GP estimator's
:func:`pdgp.models.gp_estimator.load_gp_model`, the grey box's :func:`pdgp.models.greybox.estimator.load_greybox`, DeLaN's
:func:`pdgp.models.delan.estimator.load_delan`); none of them imports it. The format itself is :mod:`pdgp.models.model_io`.
"""

from __future__ import annotations

from pathlib import Path

from pdgp.models.delan.estimator import load_delan
from pdgp.models.gp_estimator import gp_model_from_archive
from pdgp.models.greybox.estimator import load_greybox
from pdgp.models.model_io import DELAN_FORMAT_NAME, GREYBOX_FORMAT_NAME, read_archive


def load_model(path):
    """Read any pdgp model file (GP, grey box, DeLaN); predictions are bit-identical to the saved model's."""
    path = Path(path)
    header, raw = read_archive(path)
    if header.get("format") == GREYBOX_FORMAT_NAME:
        return load_greybox(path)
    if header.get("format") == DELAN_FORMAT_NAME:
        return load_delan(path)
    return gp_model_from_archive(path, header, raw)


__all__ = ["load_model"]
