"""Offline work: error statistics in the layout of the paper's Table I, the poses CSV, the demo, and evaluation
against motion capture (``mifly.offline.eval``).

May import: the core, the simulator, ``mifly.flight_recording`` and ``radar_hal``. Never the field shell,
``calibration`` or ``mifly.cli`` (hw_docs/architecture.md).
"""
