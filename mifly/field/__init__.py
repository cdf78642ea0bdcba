"""The field shell: the live pipeline of ``mifly run`` (pairing, attitude, one fix at a time, ODOMETRY, recording),
the MAVLink link to the flight controller and its emulated counterpart, and ``mifly rehearse``.

May import: the core, the simulator (the rehearsal's flight), ``mifly.flight_recording``, ``radar_hal`` and
``anchor_fw``. Never ``calibration`` (procedures), ``mifly.offline`` or ``mifly.cli`` (hw_docs/architecture.md).
"""
