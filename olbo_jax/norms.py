"""The names of the model losses' norms (section 4.1): ``||e||_2^2``, ``||e||_2`` and ``||e||_1``.

A module of its own, below both of its users: :mod:`olbo_jax.config` validates a run's loss names and codes
them as ``HParams.model_loss``, :mod:`olbo_jax.dynamics` computes the losses, and neither imports the other.
"""

# the order a traced norm index counts them (dynamics.error_norm, HParams.model_loss): never reorder, or a
# saved run's codes name other losses
NORMS = ("mse", "l2", "l1")
