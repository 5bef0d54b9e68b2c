"""Estimation: offset-free estimators and targets (:mod:`.estimator`, :mod:`.offset_free`)."""
