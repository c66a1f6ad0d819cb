"""Open-loop evaluation of the UVAE-SSM and the VPG (BNSSM) on held-out sheep and human sessions.

``predictions`` (protocols A and B for each model, and their scores), ``report`` (``evaluate``: the
``python -m models evaluate`` payload, with the lumped baseline and the noise floor beside the models),
``figures`` (matplotlib, written only on request).
"""
