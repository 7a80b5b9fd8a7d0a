"""Studies: a base case swept over lists of values, and what is written from the results.

* :mod:`~sphpoisson.studies.plan`: the study file, validated, and its runs in sweep order
  (:class:`~sphpoisson.studies.plan.Study`);
* :mod:`~sphpoisson.studies.study`: running the sweep (``sphpoisson study STUDY.toml``), its
  resumable table of results (``results.jsonl``, ``results.csv``);
* :mod:`~sphpoisson.studies.report`: the report (``report.md``, ``report.json``) read from that
  table;
* :mod:`~sphpoisson.studies.plots`: the figures of the report.
"""
