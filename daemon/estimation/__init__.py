"""Estimation: offset-free estimators and targets (:mod:`.estimator`, :mod:`.offset_free`), and the
model's parameters fitted to logged runs (:mod:`.identify`, ``tankd identify``)."""
