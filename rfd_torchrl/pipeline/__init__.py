"""Stage orchestration for the recipes: stages, caching, tasks, methods, training stages, report assembly.

Nothing here computes a result: metrics, statistics and evaluation live in
:mod:`rfd_torchrl.eval` and :mod:`rfd_torchrl.metrics`; this package runs them as cached,
seeded stages (:mod:`.stages`, :mod:`.store`), types what they return (:mod:`.schema`),
states the paper's claims as data (:mod:`.claims`) and renders the report
(:mod:`.figures`, :mod:`.markdown`, :mod:`.report`). Import the submodules directly.
"""
