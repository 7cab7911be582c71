"""Optimisation half of hil-tuner: objective, GP models, acquisitions, stage 1, stage-2 session.

Kept import-light on purpose: the CAN side imports ``tuner.objective`` and must not pull in torch.
Import submodules (``tuner.models``, ``tuner.session``) explicitly.
"""
