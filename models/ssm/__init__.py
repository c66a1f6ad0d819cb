"""The learned state-space models of MAP: networks, training, fine-tuning, checkpoints and prediction.

``nets`` (the MLP), ``uvae_ssm`` (encoder / transition / probabilistic decoder), ``bnssm`` (deterministic
autoencoder with a Bayes-by-backprop transition, and the virtual patient generator); training from
scratch: ``windows`` (the data), ``losses``, ``stage_loop`` (one stage), ``train_config`` and
``curriculum`` (``train_uvae_ssm``, ``train_bnssm``); ``fine_tune`` (the bedside transition fine-tune
and its gate); ``checkpoints`` (the shipped weights and their model card, in ``models/checkpoints/``);
``prediction`` (the controller's own multi-step prediction) and ``sigma_calibration`` (its per-step
split-conformal sigma scale).
"""
