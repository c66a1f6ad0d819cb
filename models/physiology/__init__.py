"""Synthetic physiology and its lumped baseline.

``cohort`` assembles the sheep and human cohorts from ``patient`` (the step-wise simulator of one
subject), ``params`` (the per-species parameter distributions) and ``protocols`` (the study protocols
and titration policies); ``calibration`` checks the physiology against published facts;
``noise_floor`` scores the noiseless MAP against the measured one; ``lumped`` (model and per-subject
fit), ``lumped_kalman`` (its Kalman predictor) and ``lumped_population`` (the shared-parameter model
and the report) are the paper's lumped baseline.
"""
