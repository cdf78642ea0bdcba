"""The receive side shared by both ends of the MAVLink link (``link.FlightControllerLink`` on the companion and
``emulated_fc.EmulatedFlightController``): parse one received buffer and dispatch its messages, so that a broken
message is counted, never the end of a receiving loop. Depends on pymavlink's parser only (the emulated flight
controller stays independent of the companion's codec).
"""
from __future__ import annotations

__all__ = ["handle_each"]


def handle_each(parser, data: bytes, handle, counts: dict) -> None:
    """Parse received ``data`` with ``parser`` (a ``mavlink2.MAVLink`` with robust parsing) and call
    ``handle(msg)`` for each message found. Bytes that do not parse, and each message whose handling raises, count
    once each in ``counts["bad_data"]``: a broken message never ends a receiving loop."""
    try:
        msgs = parser.parse_buffer(data) or []
    except Exception:
        msgs = []
        counts["bad_data"] += 1
    for msg in msgs:
        try:
            handle(msg)
        except Exception:
            counts["bad_data"] += 1
