"""The algorithms of section 5, each a registered :class:`AlgorithmSpec` that the stage composes its phases from.

Every algorithm is a configuration of one stage (:mod:`olbo_jax.stage`: collect, fit the model, improve the
policy, evaluate). A spec says which:

* ``model``: whether there is a model. With one the stage collects into a buffer and fits the ensemble on
  it; without (MF-TRPO) both phases are empty and the policy phase collects its own real batches;
* ``model_norm``: the model loss's norm (section 4.1; the three MB-TRPO baselines differ only here), or
  ``None`` with a model: the norms are ``Config.model_loss``, several in one program (``mb-trpo``);
* ``policy_phase``: the name of the policy phase in :data:`olbo_jax.stage.POLICY_PHASES` (``"imagined"``:
  TRPO on imagined batches; ``"real"``: TRPO on real batches; ``"olbo"``: OLBO's warm start, then its joint
  phase, :mod:`olbo_jax.olbo`);
* ``model_noise``: the state carries the learned noise of the model, ``pi~``'s ``model_log_std``
  (appendix E.1).

A new algorithm is one :func:`register` call and, if no registered policy phase fits, one phase function
(:func:`olbo_jax.stage.register_policy_phase`). Tests run every registered algorithm. This module imports
nothing of the package, so the config reads the registry without loading JAX.
"""

from __future__ import annotations

import dataclasses


@dataclasses.dataclass(frozen=True)
class AlgorithmSpec:
    """What one algorithm's stage does (module docstring)."""

    name: str
    model: bool
    model_norm: str | None
    policy_phase: str
    model_noise: bool = False
    summary: str = ""

    def __post_init__(self):
        if not self.model and (self.model_norm is not None or self.model_noise):
            raise ValueError(f"{self.name}: an algorithm without a model has no model norm or model noise")

    @property
    def losses_from_config(self) -> bool:
        """The model loss norms are ``Config.model_loss``'s, one run group each (``mb-trpo``)."""
        return self.model and self.model_norm is None


_REGISTRY: dict[str, AlgorithmSpec] = {}


def register(spec: AlgorithmSpec) -> AlgorithmSpec:
    """Adds ``spec`` under ``spec.name``; a name is registered once."""
    if spec.name in _REGISTRY:
        raise ValueError(f"algorithm {spec.name!r} is registered already")
    _REGISTRY[spec.name] = spec
    return spec


def unregister(name: str) -> None:
    """Removes a registered algorithm (a test's run-time addition)."""
    del _REGISTRY[name]


def get(name: str) -> AlgorithmSpec:
    try:
        return _REGISTRY[name]
    except KeyError:
        raise KeyError(f"unknown algorithm {name!r}; known algorithms: {', '.join(names())}") from None


def names() -> tuple[str, ...]:
    """The registered algorithms, in the order they were registered."""
    return tuple(_REGISTRY)


for _spec in (
    AlgorithmSpec("l1-mb-trpo", model=True, model_norm="l1", policy_phase="imagined",
                  summary="MB-TRPO with the model's l1 loss (section 5)"),
    AlgorithmSpec("l2-mb-trpo", model=True, model_norm="l2", policy_phase="imagined",
                  summary="MB-TRPO with the model's l2-norm loss (section 4.1)"),
    AlgorithmSpec("mse-mb-trpo", model=True, model_norm="mse", policy_phase="imagined",
                  summary="MB-TRPO with the usual squared loss (ME-TRPO's)"),
    AlgorithmSpec("mf-trpo", model=False, model_norm=None, policy_phase="real",
                  summary="model-free TRPO on real batches, the same real sample budget"),
    AlgorithmSpec("olbo", model=True, model_norm="l1", policy_phase="olbo", model_noise=True,
                  summary="OLBO: L1-MB-TRPO's warm start, then the joint phase of pi~ = (pi, M) (section 5, E.1)"),
    AlgorithmSpec("mb-trpo", model=True, model_norm=None, policy_phase="imagined",
                  summary="MB-TRPO with each of Config.model_loss's norms, in one program"),
):
    register(_spec)
del _spec
