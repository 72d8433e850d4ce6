"""The experiments wing: grids of runs, their statistics and their reports, above the core.

A grid (:mod:`.grid`) runs core jobs (``marl-vlcm train``, ``pretrain``, ``evaluate-critic``, ...) as
subprocesses and decides which of its runs to reuse, resume or rerun; the jobs of this wing build such grids
or read their run folders: ``compare``, ``critic-grid``, ``pipeline`` and ``plot-sweep``, and the research jobs
behind ``benchmarks/README.md`` (``critic-protocol``, ``pretrain-budget``, ``protocol-variants``,
``rware-curves``, ``language-report``, ``compare-tables``, ``contrast-level``, ``keep-runs``). :mod:`.stats`,
:mod:`.report` and :mod:`.results` turn the runs into figures, tables, pages and result files.

The wing imports the core; the core (every module of ``marl_vlcm`` outside this package) never imports the
wing (``tests/test_imports.py`` checks it; the CLI reaches the wing's jobs by module name alone), so no run of
a core job imports the code here, and no run's code record (``code.json``) lists it.
"""
