"""Turn a policy name or checkpoint path into a policy object.

``stay``, ``uniform``, ``greedy`` are the heuristics of :mod:`cdec_sumo.policies`;
``plus-one``, ``min-cost-flow`` and ``oaa`` are the centralised planners of
:mod:`cdec_sumo.planners`; anything else is read as a checkpoint written by ``cdec-sumo
train`` (loaded with ``torch.load(..., weights_only=True)``). Torch and the planners are
imported only when asked for.
"""

from __future__ import annotations

from pathlib import Path

from .errors import InputError
from .policies import HEURISTICS

PLANNERS = ("plus-one", "min-cost-flow", "oaa")
POLICY_NAMES = tuple(HEURISTICS) + PLANNERS


ZONED_ONLY = ("greedy",) + PLANNERS  # they read zones and zone demand (taxis)


def make_policy(spec: str, scenario, domain):
    """A policy for ``domain`` from a name in :data:`POLICY_NAMES` or a checkpoint path."""
    if spec in ZONED_ONLY and not domain.zoned:
        raise InputError(spec, "--policy", f"needs a taxi city (zones and demand); the {scenario.domain} domain "
                                           f"runs stay, uniform or a checkpoint written by train")
    if spec in HEURISTICS:
        return HEURISTICS[spec]()
    if spec in PLANNERS:
        from .planners import make_planner

        return make_planner(spec, domain)
    path = Path(spec)
    if not path.exists():
        raise InputError(spec, "--policy", f"neither a policy name ({', '.join(POLICY_NAMES)}) nor a checkpoint file")
    from .learn.checkpoint import load_policy

    return load_policy(path, scenario, domain)
