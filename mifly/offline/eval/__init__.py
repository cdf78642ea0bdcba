"""Evaluation against motion capture (hw_docs/evaluation.md).

* :mod:`mifly.offline.eval.mocap` — OptiTrack Motive CSV (format 1.2x) and TUM trajectory readers and writers.
* :mod:`mifly.offline.eval.poses` — the poses CSV of ``mifly localize`` / ``mifly run`` as input.
* :mod:`mifly.offline.eval.align` — time offset (coarse from the motion, fine by least squares) and the anchor ↔ mocap and
  body ↔ rigid-body transforms (Umeyama / joint least squares).
* :mod:`mifly.offline.eval.session` — one or several flights evaluated: Table I percentiles, availability, JSON.
* :mod:`mifly.offline.eval.report` — the plots and the self-contained HTML report.
"""
