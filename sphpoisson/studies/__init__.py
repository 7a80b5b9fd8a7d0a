"""Studies: a base case swept over lists of values, and what is written from the results.

* :mod:`~sphpoisson.studies.study`: the sweep (``sphpoisson study STUDY.toml``), its resumable
  table of results (``results.jsonl``, ``results.csv``);
* :mod:`~sphpoisson.studies.report`: the report (``report.md``, ``report.json``) read from that
  table;
* :mod:`~sphpoisson.studies.plots`: the figures of the report.
"""
