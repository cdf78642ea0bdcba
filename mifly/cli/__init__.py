"""The ``mifly`` command line: one click group per subsystem."""
