"""Which pose message each autopilot gets, and how (functional core; pure): chosen from the autopilot's HEARTBEAT
(``MAV_AUTOPILOT``) unless the user names the message (hw_docs/flight-controller.md §3).

* **PX4** (``MAV_AUTOPILOT_PX4`` = 12): ODOMETRY in LOCAL_FRD (EKF2 estimates the frame's rotation to north from
  our quaternion), the orientation covariance NaN (the attitude is PX4's own), at the fix rate.
* **ArduPilot** (``MAV_AUTOPILOT_ARDUPILOTMEGA`` = 3): VISION_POSITION_ESTIMATE in NED with the anchor heading
  applied. Its MAVLink visual-odometry backend (``VISO_TYPE=1``) takes an ODOMETRY position as NED whatever its
  frame, so a LOCAL_FRD position would be turned by the heading; it checks only the first covariance element for
  NaN, and a NaN rotation variance becomes an internal error that blocks arming until a reboot — so every entry is
  finite here, the rotation block :data:`ARDUPILOT_ATTITUDE_SIGMA_RAD`² (a stated variance of the attitude we echo,
  used by EKF3 only where it fuses external-navigation yaw, which it should not); EKF3 ignores external-navigation
  samples less than 20 ms apart, so fixes closer than that to the last one sent are not sent (counted).
* Anything else (or no heartbeat yet): ODOMETRY, the MAVLink standard.

An explicit ``--message`` wins; with ArduPilot the finite covariance and the 20 ms spacing still apply, and ODOMETRY
to ArduPilot is sent as asked but said to be wrong in ``why``.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["PoseOutput", "output_for", "MESSAGES", "MAV_AUTOPILOT_PX4", "MAV_AUTOPILOT_ARDUPILOTMEGA",
           "ARDUPILOT_ATTITUDE_SIGMA_RAD", "ARDUPILOT_MIN_INTERVAL_S"]

MAV_AUTOPILOT_ARDUPILOTMEGA = 3
MAV_AUTOPILOT_PX4 = 12
#: What ``--message`` accepts.
MESSAGES = ("auto", "odometry", "vision-position-estimate")
#: 1-σ of the attitude sent to ArduPilot (the autopilot's own, echoed), rad: 2°.
ARDUPILOT_ATTITUDE_SIGMA_RAD = 0.035
#: EKF3 drops external-navigation samples closer than this to the previous one, s.
ARDUPILOT_MIN_INTERVAL_S = 0.020

_NAMES = {MAV_AUTOPILOT_PX4: "PX4", MAV_AUTOPILOT_ARDUPILOTMEGA: "ArduPilot"}


@dataclass(frozen=True, eq=False)
class PoseOutput:
    """How poses go to this autopilot.

    Attributes:
        message: "odometry" or "vision-position-estimate".
        autopilot: the MAV_AUTOPILOT it was chosen for (None: not known yet).
        min_interval_s: a fix whose instant is closer than this to the last one sent is not sent, s (0: none).
        rotation_cov_rad2: (3, 3) the orientation covariance sent, rad², or None (NaN: unknown).
        why: one line for the status and the summary.
    """

    message: str
    autopilot: int | None
    min_interval_s: float
    rotation_cov_rad2: np.ndarray | None
    why: str

    def to_json(self) -> dict:
        return {"message": self.message, "autopilot": self.autopilot,
                "autopilot_name": _NAMES.get(self.autopilot, "unknown" if self.autopilot is None else "other"),
                "min_interval_s": self.min_interval_s, "why": self.why}


def output_for(autopilot: int | None, requested: str = "auto") -> PoseOutput:
    """The :class:`PoseOutput` for an autopilot (``MAV_AUTOPILOT`` of its heartbeat, or None) and the user's
    ``requested`` message (one of :data:`MESSAGES`)."""
    if requested not in MESSAGES:
        raise ValueError(f"message must be one of {', '.join(MESSAGES)}, got {requested!r}")
    if autopilot is not None and (isinstance(autopilot, bool) or not isinstance(autopilot, (int, np.integer))):
        raise ValueError(f"autopilot must be a MAV_AUTOPILOT integer or None, got {autopilot!r}")
    ardu = autopilot == MAV_AUTOPILOT_ARDUPILOTMEGA
    rot = np.eye(3) * ARDUPILOT_ATTITUDE_SIGMA_RAD ** 2 if ardu else None
    gap = ARDUPILOT_MIN_INTERVAL_S if ardu else 0.0
    if requested == "auto":
        if ardu:
            return PoseOutput("vision-position-estimate", autopilot, gap, rot,
                              "ArduPilot: VISION_POSITION_ESTIMATE in NED (its MAVLink backend takes ODOMETRY's "
                              "position as NED), finite covariance, at most 50 Hz; without GNSS the anchor heading "
                              "must be magnetic unless an origin is set (--set-origin)")
        if autopilot == MAV_AUTOPILOT_PX4:
            return PoseOutput("odometry", autopilot, 0.0, None, "PX4: ODOMETRY in LOCAL_FRD")
        who = "no autopilot heartbeat yet" if autopilot is None else f"MAV_AUTOPILOT {int(autopilot)}"
        return PoseOutput("odometry", autopilot, 0.0, None, f"{who}: ODOMETRY (the MAVLink standard)")
    why = f"--message {requested}"
    if ardu and requested == "odometry":
        why += (" (ArduPilot takes ODOMETRY's LOCAL_FRD position as NED: every position is turned by the anchor "
                "heading; use vision-position-estimate)")
    elif ardu:
        why += " (ArduPilot: finite covariance, at most 50 Hz)"
    return PoseOutput(requested, autopilot, gap, rot, why)
