"""LivePipeline.run with stand-in radars and link (no ptys, no UDP): simulated frames delivered on a clock that
the test controls, so the "never a stale pose" rules are checked deterministically — each fix sent once, nothing
sent while the link is down, reset_counter up at a radar reconnect and when the link returns."""
from __future__ import annotations

import threading
from dataclasses import dataclass

import numpy as np

from mifly.core.localizer import Localizer
from mifly.field.pairing import Pair
from mifly.field.pipeline import LivePipeline, PipelineConfig
from mifly.sim import Scenario, simulate_flight, trajectory_linear
from radar_hal.streaming import StreamedFrame
from radar_hal.protocol.frame_message import encode_frame_message


class Clock:
    """Test-controlled time: it only moves when a stand-in radar delivers a frame."""

    def __init__(self):
        self.t = 0.0
        self.lock = threading.Lock()

    def __call__(self):
        with self.lock:
            return self.t


class FakeRadar:
    """Registers the pipeline's callback; the Feeder delivers its frames."""

    def __init__(self, name, frames, feeder, reconnect_at=None):
        self.name, self.frames, self.feeder, self.reconnect_at = name, frames, feeder, reconnect_at
        self.stream_error = None
        self.stats = None

    def start(self, callback, frame_interval_s=None):
        self.feeder.register(self, callback)

    def stop(self):
        pass


class Feeder:
    """Delivers both radars' frames in time order, moving the clock to each frame's time, each once the pipeline
    has handled the one before (and localized any pair it completed). A frame of radar H at index
    ``reconnect_at`` and later comes with session 1 and frame numbers restarting (a reconnect)."""

    def __init__(self, clock):
        self.clock, self.callbacks, self.handled = clock, {}, 0
        self.cond = threading.Condition()
        self.done = threading.Event()

    def register(self, radar, callback):
        self.callbacks[radar.name] = (radar, callback)
        if len(self.callbacks) == 2:
            threading.Thread(target=self._run, daemon=True).start()

    def frame_handled(self):
        with self.cond:
            self.handled += 1
            self.cond.notify_all()

    def _run(self):
        items = sorted(((f.timestamp_s, name, k, f) for name, (r, _) in self.callbacks.items()
                        for k, f in enumerate(r.frames)), key=lambda x: x[0])
        for n, (t, name, k, f) in enumerate(items):
            radar, cb = self.callbacks[name]
            session = int(radar.reconnect_at is not None and k >= radar.reconnect_at)
            fn = k - radar.reconnect_at if session else k
            with self.clock.lock:
                self.clock.t = t
            cb(StreamedFrame(f, encode_frame_message(fn, f.codes), t, session))
            with self.cond:
                if not self.cond.wait_for(lambda: self.handled > n, timeout=30):
                    break
        self.done.set()


@dataclass
class State:
    up: bool
    reason: str = ""


class FakeLink:
    """Up except during ``down``; records what is sent; the attitude time mapping is the identity."""

    class timesync:  # noqa: N801 - mimics the link's attribute
        synced = True

        @staticmethod
        def fc_to_host_s(t):
            return t

    def __init__(self, clock, down):
        self.clock, self.down, self.sent, self.velocities = clock, down, [], []

    @property
    def state(self):
        t = self.clock()
        return State(not (self.down[0] <= t < self.down[1]))

    def send_odometry(self, t_fix, position, R, cov, *, reset_counter, velocity_m_s=None, velocity_cov_m2_s2=None):
        if not self.state.up:
            return type("R", (), {"sent": False, "reason": "link lost"})()
        self.sent.append((t_fix, reset_counter, self.clock()))
        self.velocities.append((reset_counter, velocity_m_s, velocity_cov_m2_s2))
        return type("R", (), {"sent": True, "t_write_s": self.clock(), "reason": None})()


def run_fed(pipeline, feeder, timeout_s: float = 60.0):
    """Run ``pipeline`` on the frames ``feeder`` delivers, each frame counted as handled once the pair it completed
    (if any) was localized, until the feeder has delivered them all; returns the RunSummary."""
    handle, process = pipeline._handle_frame, pipeline._process_pair

    def handle_frame(name, sf):
        out = handle(name, sf)
        if not any(isinstance(e, Pair) for e in out):
            feeder.frame_handled()
        return out

    def process_pair(pair, t_paired_s=None):
        try:
            process(pair, t_paired_s)
        finally:
            feeder.frame_handled()
    pipeline._handle_frame, pipeline._process_pair = handle_frame, process_pair
    stop = threading.Event()
    threading.Thread(target=lambda: (feeder.done.wait(timeout_s), stop.set()), daemon=True).start()
    return pipeline.run(stop=stop)


def test_live_pipeline_rules_on_a_controlled_clock():
    scenario = Scenario(noise_free=True, seed=1, frame_period_s={"H": 0.05, "V": 0.052},
                        frame_phase_s={"H": 0.001, "V": 0.011})
    trajectory = trajectory_linear((0.1, -2.0, 0.1), (0.2, 0.1, 0.0), duration_s=2.0)
    flight = simulate_flight(scenario, trajectory)
    loc = Localizer({n: scenario.config_for(n) for n in "HV"}, {"H": scenario.anchor.f_h_hz, "V": scenario.anchor.f_v_hz},
                    scenario.true_calibration)
    clock = Clock()
    feeder = Feeder(clock)
    radars = {"H": FakeRadar("H", flight.frames["H"], feeder, reconnect_at=14),
              "V": FakeRadar("V", flight.frames["V"], feeder)}
    link = FakeLink(clock, down=(1.2, 1.5))
    p = LivePipeline(radars, loc, link=link, heading_deg=0.0, heading_source="test", clock=clock,
                     frame_interval_s={"H": 0.05, "V": 0.052},
                     config=PipelineConfig(max_fix_age_s=1.0, reacquire_gap_s=0.5, velocity_window_s=0.3))
    imu = flight.imu
    for i, (t, rpy) in enumerate(zip(imu.t_s - scenario.imu_clock_offset_s, imu.rpy_rad)):
        p.attitude.add(t, rpy, i)
    s = run_fed(p, feeder)
    assert s.fixes >= 20 and s.stale_sent == 0
    t_sent = [t for t, _, _ in link.sent]
    assert t_sent == sorted(set(t_sent)) and len(t_sent) == s.sent  # each once, in order
    assert not any(1.2 <= w < 1.5 for _, _, w in link.sent)  # nothing while the link was down
    counters = [c for _, c, _ in link.sent]
    assert counters[0] == 1 and counters == sorted(counters)
    t_reconnect = flight.frames["H"][14].timestamp_s
    before = [c for t, c, _ in link.sent if t < t_reconnect - 0.05]
    after_reconnect = [c for t, c, _ in link.sent if t_reconnect + 0.05 < t < 1.2]
    after_link = [c for t, c, _ in link.sent if t >= 1.5]
    assert before and after_reconnect and after_link
    assert after_reconnect[0] > before[-1] and after_link[0] > after_reconnect[-1]
    assert s.sent < s.fixes  # the fixes made while the link was down were not sent (nor later)
    # ODOMETRY velocity: none for the first fixes after each reset (too few to fit a line through), then the
    # flight's constant velocity within its stated covariance
    by_counter = {}
    for c, v, cov in link.velocities:
        by_counter.setdefault(c, []).append((v, cov))
    for c, seq in by_counter.items():
        assert seq[0][0] is None, f"reset_counter {c}: a velocity from a single fix"
    with_v = [(v, cov) for v, cov in (x[1:] for x in link.velocities) if v is not None]
    assert len(with_v) >= 10 and s.velocity_sent == len(with_v)
    for v, cov in with_v:
        e = np.asarray(v) - np.array([0.2, 0.1, 0.0])
        assert float(e @ np.linalg.solve(cov, e)) < 16.3  # χ²(3) at 0.999
