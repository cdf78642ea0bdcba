"""Evaluation against motion capture (hw_docs/evaluation.md).

* :mod:`mifly.offline.eval.mocap` — OptiTrack Motive CSV (format 1.2x) and TUM trajectory readers and writers.
* :mod:`mifly.offline.eval.poses` — the poses CSV of ``mifly localize`` / ``mifly run`` as input.
* :mod:`mifly.offline.eval.time_offset` — the coarse time offset from the motion; the mocap interpolator; the
  alignment's refusal thresholds (``LIMITS``) and ``AlignmentError``.
* :mod:`mifly.offline.eval.transforms` — ``RigidTransform``, Umeyama, given poses read from YAML / JSON.
* :mod:`mifly.offline.eval.align` — the joint least squares: time offset, anchor ↔ mocap and body ↔ rigid-body
  transforms, with their σ.
* :mod:`mifly.offline.eval.session` — one or several flights evaluated: Table I percentiles, availability, JSON.
* :mod:`mifly.offline.eval.report` — the plots and the self-contained HTML report.
"""
