"""Collective reinforcement learning on the count model (thesis chapters 5 and 6, appendix B).

One decentralised policy ``pi(j | i, o, t)`` is trained for the whole fleet from count samples
of the collective sampler, never from agent trajectories. Thesis names are kept:

========================  =====================================================================
``n_s, n_sa, n_sas``      count tables of a sample (:mod:`cdec_sumo.counts`)
``pi``                    the shared policy network (:mod:`.policy`)
``f_w(i, j, o)``          factored critic (:mod:`.critics`, chapter 5, B.2.1)
``Q_w(n_sa, d)``          global taxi critic (:mod:`.critics`, chapter 6, B.2.2)
``Q_t(i, j), V_t(i)``     individual values by DP on one sample, Thm 5.2 (:mod:`.values`)
``x_t, x_sa``             average (mean) flow of D-SPAIT (:mod:`.avgflow`)
========================  =====================================================================

Modules: :mod:`.hparams` (the one hyper-parameter dataclass), :mod:`.loop` (the one training
loop, with the fC / C / global critic updates), one module per algorithm family
(:mod:`.fafc`: fafc, fafc-0, ac, afc, fac, ga, ra; :mod:`.mcac`; :mod:`.ccac`;
:mod:`.baselines`: vanilla-ac, fa-avg-flow, smfu), :mod:`.algorithms` (the registry by name),
:mod:`.checkpoint` and :mod:`.commands` (``cdec-sumo train`` / ``evaluate``).

This package imports torch; nothing outside it does, except through :mod:`cdec_sumo.registry`
when a checkpoint is loaded. It knows the domain interface, and the taxi domain only where the
thesis's critic is taxi-specific (B.2.2).
"""
