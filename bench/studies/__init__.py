"""The studies: each module is the library behind one ``bench`` verb or one part of one.

``bench compare`` (the paper's studies beside the paper's values, under ``results/paper/``):

* :mod:`bench.studies.compare`: the verb itself: the paper's cases (the joint's and the
  arm's), their runs and reuse, the figures, and the files it writes;
* :mod:`bench.studies.tables`: Tables 3, 4, 6 and 7, the paper's values beside ours, cell
  by cell, with the status of each run that is not ``ok``; the Markdown tables;
* :mod:`bench.studies.claims`: each claim of the paper's text, reproduced or not
  (``claims.md``);
* :mod:`bench.studies.audits`: the physical consistency audit (``audit.md``): the input
  the joint needs at rest, the arm's kinetic energy and momentum;
* :mod:`bench.studies.timing`: compute time per controller beside the paper's
  (``timing.local.md``), and the run time spent per controller;
* :mod:`bench.studies.beyond`: beyond the paper, NMPC and MPC-JL beside MPC-FL
  (``beyond.md``).

The other verbs:

* :mod:`bench.studies.robust`: ``bench robust``, each config's ``[robustness]`` draws of
  the plant beside its nominal run;
* :mod:`bench.studies.solvers`: ``bench solvers``, the QPs the MPC controllers solve,
  replayed on every QP back end;
* :mod:`bench.studies.speed`: ``bench speed``, MPC-FL's step and whole runs timed on each
  engine;
* :mod:`bench.studies.hold`: ``bench hold-study``, the FL law held as ``u`` or ``v``
  between samples, at several control intervals;
* :mod:`bench.studies._common`: the config checks the speed and hold studies share.

Only :mod:`bench.cli`, ``noxfile.py`` and the tests import a study; a study imports the
rest of bench (:mod:`bench.experiments`, :mod:`bench.config`, ...) and other studies.
"""
