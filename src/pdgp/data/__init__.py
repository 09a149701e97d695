"""Data, the bottom layer beside :mod:`pdgp.physics`: what pdgp learns from.

:mod:`~pdgp.data.dataset` is the dataset format (``Dataset``, ``save_dataset``, ``load_dataset``,
``validate_arrays``, atomic writes); :mod:`~pdgp.data.log_import` turns a robot's CSV log into a
dataset (``import_log``, ``import_csv``: resampling, zero-phase filtering, differentiation).
"""
