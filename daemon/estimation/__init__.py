"""Estimation of the plant from data: the model's parameters fitted to logged runs
(:mod:`daemon.estimation.identify`, ``tankd identify``) and the online state and
disturbance estimation of the offset-free controllers."""
