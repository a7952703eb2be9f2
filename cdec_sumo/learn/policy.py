"""The shared decentralised policy ``pi(j | i, o(i, n_s, d_t), t)`` as a torch network (§2.2.1, B.2).

Every agent runs the same network. It is evaluated once per local state, since all agents in a
state share an observation: ``obs [..., S, D] -> log pi [..., S, A]``. Layout of the taxi
observation (see :meth:`TaxiDomain.observation`): own state one-hot (zone, busy level), then
the free taxis and the demand of each action slot's zone (counts / M), then the period one-hot.

- :class:`PolicyNet` closed loop: layer norm on the count features (B.1), an MLP with ReLU
  (hidden (18, 18) for taxi, B.2), a soft-max over the valid action slots only.
- ``open_loop=True``: ``pi(j | i, t)``, the same MLP on the one-hot of the state and period
  only (fAfC-0, SMFU, fA+avg-flow).
- :class:`TorchPolicy` wraps a network into the numpy policy interface of
  :mod:`cdec_sumo.policies` so the sampler and the SUMO bridge can run a trained policy.

Imports numpy and torch; knows the domain interface only.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np
import torch
from torch import nn

MASKED_LOGIT = -1e9  # finite, so that 0 * log pi stays 0 for invalid slots


@dataclass(frozen=True)
class ObsLayout:
    """Which columns of an observation are codes (one-hot) and which are counts."""

    dim: int
    state: tuple[int, int]  # [start, stop) of the one-hot own state
    counts: tuple[int, int]  # [start, stop) of the count features (normalised by M)
    period: tuple[int, int]  # [start, stop) of the one-hot period

    def to_dict(self) -> dict:
        return {k: list(v) if isinstance(v, tuple) else v for k, v in asdict(self).items()}

    @classmethod
    def from_dict(cls, d: dict) -> "ObsLayout":
        return cls(int(d["dim"]), tuple(d["state"]), tuple(d["counts"]), tuple(d["period"]))


def obs_layout(domain) -> ObsLayout:
    """The observation layout of ``domain`` (:meth:`cdec_sumo.domain.Domain.obs_layout`)."""
    return ObsLayout.from_dict(domain.obs_layout())


def mlp(n_in: int, hidden: tuple[int, ...], n_out: int) -> nn.Sequential:
    layers: list[nn.Module] = []
    for h in hidden:
        layers += [nn.Linear(n_in, h), nn.ReLU()]
        n_in = h
    layers.append(nn.Linear(n_in, n_out))
    return nn.Sequential(*layers)


class PolicyNet(nn.Module):
    """``log pi(j | i, o, t)`` for every state: [..., S, D] observations -> [..., S, A]."""

    def __init__(self, layout: ObsLayout, valid: np.ndarray, horizon: int,
                 hidden: tuple[int, ...] = (18, 18), open_loop: bool = False,
                 noop_action: int | None = None, noop_logit: float = 0.0):
        super().__init__()
        self.layout, self.horizon, self.open_loop = layout, horizon, open_loop
        S, A = valid.shape
        self.register_buffer("valid", torch.as_tensor(np.asarray(valid, bool)))
        if open_loop:
            # pi(j | i, t): the network sees the one-hot of the state and of the period only.
            self.net = mlp(S + horizon, hidden, A)
        else:
            c0, c1 = layout.counts
            self.norm = nn.LayerNorm(c1 - c0)  # B.1: counts differ in magnitude between domains
            self.net = mlp(layout.dim, hidden, A)
        if noop_action is not None and noop_logit:
            with torch.no_grad():  # start near "do nothing" (HyperParams.init_noop_logit)
                self.net[-1].bias[noop_action] += noop_logit

    def logits(self, obs: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        """Unmasked logits [..., S, A]; ``t`` [...] (long) is the period of each leading index."""
        if self.open_loop:
            S = self.valid.shape[0]
            codes = torch.cat([
                torch.eye(S, device=obs.device).unsqueeze(0).expand(self.horizon, S, S),
                torch.eye(self.horizon, device=obs.device).unsqueeze(1).expand(self.horizon, S, self.horizon),
            ], -1)  # [H, S, S + H]
            table = self.net(codes)  # [H, S, A]: one row per (period, state)
            return table[t.clamp(max=self.horizon - 1)]
        c0, c1 = self.layout.counts
        x = torch.cat([obs[..., :c0], self.norm(obs[..., c0:c1]), obs[..., c1:]], -1)
        return self.net(x)

    def forward(self, obs: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        """``log pi`` [..., S, A], exactly -1e9-ish (probability 0) on invalid slots."""
        z = self.logits(obs, t).masked_fill(~self.valid, MASKED_LOGIT)
        return torch.log_softmax(z, -1)


class TorchPolicy:
    """A trained :class:`PolicyNet` behind the numpy ``probs(domain, obs, n_s, d_t, t)`` interface."""

    centralised = False

    def __init__(self, net: PolicyNet, name: str = "learned"):
        self.net = net.eval()
        self.name = name

    def probs(self, domain, obs, n_s, d_t, t) -> np.ndarray:
        with torch.no_grad():
            x = torch.as_tensor(np.asarray(obs), dtype=torch.float32)
            tt = torch.full(x.shape[:-2], int(t), dtype=torch.long)
            pi = self.net(x, tt).exp().double().numpy()
        pi = np.where(domain.valid, pi, 0.0)
        return pi / pi.sum(-1, keepdims=True)
