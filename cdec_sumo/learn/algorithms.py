"""Every learning algorithm by name: ``make_learner("fafc", domain, hp, seed)``.

Local rewards (chapter 5): fafc, fafc-0, ac, afc, fac, ga, ra. Global rewards (chapter 6):
mcac, ccac, vanilla-ac, fafc-g (fAfC with the global reward shared by the agents). Average-flow baselines (open loop): fa-avg-flow, smfu. Names are
matched case-insensitively and "+" may stand for "-" (``fA+avg-flow``).
"""

from __future__ import annotations

from ..errors import InputError
from .baselines import SMFU, FAAvgFlow, VanillaAC
from .ccac import CCAC
from .fafc import AC, FAC, GA, RA, AfC, FAfC, FAfC0, FAfCG
from .hparams import HyperParams
from .loop import Learner
from .mcac import MCAC

ALGORITHMS: dict[str, type[Learner]] = {
    cls.name: cls for cls in (FAfC, FAfC0, FAfCG, AC, AfC, FAC, GA, RA, MCAC, CCAC, VanillaAC, FAAvgFlow, SMFU)
}


def canonical_name(name: str, source: str = "--algo") -> str:
    key = name.strip().lower().replace("+", "-").replace("_", "-")
    if key not in ALGORITHMS:
        raise InputError(source, None, f"unknown algorithm {name!r} (have: {', '.join(ALGORITHMS)})")
    return key


def make_learner(name: str, domain, hp: HyperParams | None = None, seed: int = 0) -> Learner:
    return ALGORITHMS[canonical_name(name)](domain, hp or HyperParams(), seed)
