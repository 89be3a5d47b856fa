"""Campaigns: a matrix of scenario runs, in parallel, resumable, each with its recording, results and a report.

``spec`` the campaign file (schema, checks, expansion into runs, ``--set`` and ``--only``); ``runner`` one run
and its key; ``executors`` the local process pool and the Dask cluster; ``results`` results.csv; ``report``
report.md with the thesis's Tables 7-10, the 6.1.9 simulation study and the fault sweep; ``cli`` the command.
The built-in campaigns are ``hil/campaigns/*.toml``.
"""
