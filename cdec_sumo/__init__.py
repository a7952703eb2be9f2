"""cdec-sumo: collective multi-agent RL for taxi fleets, validated in SUMO.

Data flows scenario -> model (counts, sampler, domain) -> learning -> SUMO bridge ->
visualisation, with the CLI on top. The abstract model (``counts``, ``sampler``,
``domain``, ``domains``, ``agent_based``, ``policies``) never imports SUMO or Rerun.
"""

__version__ = "0.1.0"
