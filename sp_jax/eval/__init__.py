"""Evaluation: bench files (`bench`), touchable + air metrics (`metrics`), tables and figures (`report`), batched
generation over a bench (`run`), `sp-jax eval` (`cli`) and the RoboAfford-Eval converter (`roboafford`)."""
