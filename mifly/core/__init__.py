"""The core: conventions, DSP, detection, geometry, the single-shot localizer, the IMU–radar filter, and the records
they consume and produce (the drone's calibration record, observations, fixes). Pure functions and small classes on
documented numpy shapes; no device, file or network I/O.

May import: ``radar_hal`` (the frame record and the chirp configuration it consumes) and ``anchor_fw`` (the
modulation plan). Never ``calibration``, ``mifly.field``, ``mifly.offline``, ``mifly.sim`` or ``mifly.cli``
(hw_docs/architecture.md).
"""
