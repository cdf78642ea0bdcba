"""MAVLink 2 (common dialect) link between the localizer and a flight controller (PX4 EKF2, ArduPilot EKF3).

Conventions: hw_docs/frames.md §10 (anchor ↔ LOCAL_FRD, body ↔ BODY_FRD, anchor heading); wiring and flight-stack
parameters: hw_docs/flight-controller.md.

Pure modules (no I/O):

* :mod:`mifly.field.mavlink.fc_frames` — ``anchor_to_local_frd(p)`` / ``local_frd_to_anchor(p)`` (positions and vectors,
  ``(..., 3)``), ``body_to_body_frd(v)`` / ``body_frd_to_body(v)``, ``quat_local_frd_from_body_frd(R_df_a)`` (the
  ODOMETRY ``q``), ``attitude_from_fc(q_ned_frd, heading_deg) -> R_df_a`` (ATTITUDE_QUATERNION → body→anchor) and
  ``fc_attitude_from_anchor(R_df_a, heading_deg) -> q_ned_frd``, ``pose_covariance_21(position_cov_m2,
  rotation_cov_rad2=None, cross_cov=None)`` (anchor-frame inputs → the 21 floats in LOCAL_FRD, MAVLink order),
  ``covariance_6x6_from_21(c21)``, ``quality_from_covariance(position_cov_m2) -> int`` (ODOMETRY ``quality``, %),
  ``ned_from_anchor(heading_deg)`` (anchor axes → NED, for VISION_POSITION_ESTIMATE).
* :mod:`mifly.field.mavlink.odometry` — ``odometry_message(time_usec, position_m, R_df_a, position_cov_m2, ...,
  velocity_m_s=None, reset_counter=0)`` (LOCAL_FRD / BODY_FRD) and ``vision_position_estimate_message(...,
  heading_deg=...)`` (anchor-centred NED, as flight stacks read that message) build pymavlink message objects
  (anchor-frame inputs, frames.md §10 mapping applied); ``encode(msg, system_id, component_id) -> bytes``
  and ``decode(data) -> list`` (pymavlink's own parser).
* :mod:`mifly.field.mavlink.receiving` — ``handle_each(parser, data, handle, counts)``: a receiving loop's
  parse-and-dispatch of one buffer, broken messages counted in ``counts["bad_data"]``.
* :mod:`mifly.core.timesync` — ``TimeSync``: the flight controller's clock against the host's from TIMESYNC
  exchanges (``add_exchange(t_host_sent_s, t_fc_s, t_host_received_s)``; ``synced``, ``offset_s``, ``jitter_s``,
  ``drift_ppm``, ``host_to_fc_s(t)``, ``fc_to_host_s(t)``, ``host_to_fc_usec(t_host_s)``).
* :mod:`mifly.field.mavlink.attitude_buffer` — ``AttitudeBuffer``: recent ``R_df_a`` samples on the FC clock,
  ``lookup(t_fc_s) -> (R_df_a | None, reason)`` by spherical interpolation, never extrapolating.
* :mod:`mifly.field.mavlink.signing` — MAVLink 2 signing: the key file (``load_key``, ``write_key_file``,
  ``new_key``; owner-only mode enforced, the key in no message) and ``SignatureCheck.check(msgbuf) -> cause | None``
  (unsigned, bad_signature, replayed, other_link_id; the signature verified before a stream's timestamp moves).
* :mod:`mifly.field.mavlink.trust` — ``AttitudeContinuity`` (an attitude sample that turned further than the body
  rates allow is refused), the refusal causes' words (``CAUSE_TEXT``, ``refusal_text``).

Device shell:

* :mod:`mifly.field.mavlink.link` — ``FlightControllerLink(url, *, heading_deg, baud=..., clock=time.monotonic,
  on_message=None, ...)``: any pymavlink connection string (serial device + baud, ``udpin:``, ``udpout:``,
  ``tcp:``). ``start()`` / ``stop()`` (or ``with``); ``wait_heartbeat(timeout_s) -> bool``; ``state`` →
  ``LinkState(up, reason, ...)``; ``attitude_at(t_host_s, wait_s=0.0)`` → ``AttitudeResult(R_df_a | None, reason,
  t_host_s)`` with reason one of ``"link lost"``, ``"no time sync"``, ``"not yet"``, ``"gap"``, ``"too old"``;
  ``fc_time_usec(t_host_s)``; ``send_odometry(...)`` / ``send_vision_position_estimate(...)`` (anchor-frame pose,
  host-clock fix instant) → ``SendResult(sent, data, t_write_s, reason, time_usec)``; ``stats()``.
  ``on_message(MavlinkEvent)`` is called with every message received and sent (``direction`` ``"rx"``/``"tx"``,
  raw ``data`` bytes, host ``t_host_s``, ``msg_type``, decoded ``fields`` dict) — only messages of the trusted
  autopilot; refused ones go to ``on_refused(event, cause)`` and are counted (``trust_status()``). ``signing_key``,
  ``link_id``, ``target`` set the link's security (hw_docs/flight-controller.md §8).
* :mod:`mifly.field.mavlink.emulated_fc` — ``EmulatedFlightController(truth, heading_deg=..., seed=0, ...)`` on
  loopback UDP (or ``bind_host``/``bind_port``; ``signing_key`` signs and checks with pymavlink's own code, and
  SETUP_SIGNING installs a key as PX4 does): ``start()``, ``url_for_companion``, ``received() -> list[ReceivedPose]`` (with the truth at each
  pose's ``time_usec``), ``wait_received(n, timeout_s)``, ``attitude_gap(at_s, duration_s)``,
  ``link_drop(at_s, duration_s)``, ``stats()``, ``stop()``.
"""
