"""Rerun recordings of both simulators: the map, zone fills, flows, vehicles, series and KPIs.

``layout`` says what goes where (entity paths, map geometry, colours, the blueprint),
``record`` logs the abstract model (:class:`~cdec_sumo.viz.record.ModelRecorder`) and a SUMO
run (:class:`~cdec_sumo.viz.record.SumoRecorder`, an observer of the bridge) into one file
through ``writer`` (the rerun calls; in a forked writer process where it can, so that the
recording costs the run little), ``readback`` reads a recording back into plain tables,
``commands`` is ``cdec-sumo view``.
Only this package imports rerun; nothing outside it imports this package except the CLI.
"""
