# The anchor's state (pending / active / saved configuration, output switch) and
# its command loop over a byte stream (USB CDC on the board, a pty in the emulator).

import commands
import config_store
import pwm_plan

CHANNELS = config_store.CHANNELS
LONG_LINE = object()   # marker LineReader returns for an over-long line


class LineReader:
    """Splits a byte stream into lines at CR, LF or CRLF, bounding their length."""

    def __init__(self, max_len=commands.MAX_LINE):
        self.max_len = max_len
        self._buf = bytearray()
        self._long = False
        self._after_cr = False

    def feed(self, b):
        """Feed one byte (int). Returns a complete line (bytes), LONG_LINE, or None."""
        if b == 0x0A and self._after_cr:
            self._after_cr = False
            return None
        self._after_cr = b == 0x0D
        if b == 0x0A or b == 0x0D:
            if self._long:
                self._long = False
                self._buf = bytearray()
                return LONG_LINE
            line = bytes(self._buf)
            self._buf = bytearray()
            return line
        if self._long:
            return None
        if len(self._buf) >= self.max_len:
            self._long = True
            self._buf = bytearray()
            return None
        self._buf.append(b)
        return None


def _printable(line):
    for b in line:
        if b != 0x09 and (b < 0x20 or b > 0x7E):
            return False
    return True


def _blank(line):
    for b in line:
        if b != 0x20 and b != 0x09:
            return False
    return True


class AnchorApp:
    """Anchor logic over a port.Port and a config_store.ConfigStore.

    pending: the configuration GET shows and SET edits; active: what the PWM
    outputs; saved: what flash holds (None when running on the default).
    """

    FW_VERSION = "1.1.0"

    def __init__(self, port, store):
        self.port = port
        self.store = store
        self.pending = config_store.default_config()
        self.active = None
        self.saved = None
        self.plan = None
        self.outputs = False
        self.source = "default"
        self.detail = ""
        self.reboot_requested = False
        self._uptime_ms = 0
        self._last_ticks = 0

    # --- lifecycle -----------------------------------------------------------
    def boot(self, write):
        self._last_ticks = self.port.ticks_ms()
        cfg, source, detail = self.store.load()
        self.source, self.detail = source, detail
        self.saved = config_store.copy_config(cfg) if source.startswith("flash") else None
        self.outputs = source.startswith("flash")
        try:
            self.apply_config(cfg, self.plan_config(cfg))
        except commands.ProtoError as exc:
            self.source = "default_corrupt"
            self.detail = "saved configuration not reachable: %s %s" % (exc.field, exc.msg)
            self.outputs = False
            cfg = config_store.default_config()
            self.apply_config(cfg, self.plan_config(cfg))
        self.pending = config_store.copy_config(cfg)
        write("READY proto=%d fw=%s source=%s outputs=%s\n" % (
            commands.PROTO_VERSION, self.FW_VERSION, self.source, "on" if self.outputs else "off"))
        if self.source != "flash" or self.detail:
            code = {"default": "config_missing", "flash_recovered": "config_recovered"}.get(
                self.source, "config_corrupt")
            write("WARN code=%s msg=%s\n" % (
                code, commands.clean_text(self.detail + ("; outputs off" if not self.outputs else ""))))

    def serve(self, read, write):
        """Answer request lines from read(1) until it returns nothing (end of stream)."""
        reader = LineReader()
        while True:
            chunk = read(1)
            if not chunk:
                return
            b = chunk[0]
            if isinstance(b, str):
                b = ord(b)
            line = reader.feed(b)
            if line is None:
                continue
            reply = self.handle_line(line)
            if reply is None:
                continue
            write(reply)
            if self.reboot_requested:
                self.port.sleep_ms(100)   # let USB drain the reply before the reset
                self.port.reset()

    def handle_line(self, line):
        """Exactly one reply (str) for a request line (bytes or LONG_LINE); None for a blank line."""
        try:
            if line is LONG_LINE:
                return commands.format_err(None, "too_long", None, "line longer than %d bytes" % commands.MAX_LINE)
            if not _printable(line):
                return commands.format_err(None, "bad_encoding", None, "only printable ASCII is accepted")
            if _blank(line):
                return None
            return commands.dispatch(self, line.decode())
        except Exception as exc:   # a bug must not kill the loop or leave a line unanswered
            return commands.format_err(None, "internal", None, "%s: %s" % (type(exc).__name__, exc))

    # --- configuration -------------------------------------------------------
    def plan_config(self, cfg):
        """{sysclk_hz, h: plan, v: plan} for cfg; ProtoError(bad_value, field) if not producible."""
        sysclk = cfg["sysclk_hz"]
        if sysclk == 0:
            try:
                sysclk = pwm_plan.choose_sysclk_mhz([cfg[ch]["f_mhz"] for ch in CHANNELS])
            except ValueError as exc:
                raise commands.ProtoError("bad_value", "sysclk_hz", str(exc))
        plan = {"sysclk_hz": sysclk}
        for ch in CHANNELS:
            try:
                plan[ch] = pwm_plan.plan_mhz(cfg[ch]["f_mhz"], cfg[ch]["duty_ppm"], sysclk)
            except ValueError as exc:
                raise commands.ProtoError("bad_value", ch + "_f_hz", str(exc))
        return plan

    def apply_config(self, cfg, plan):
        try:
            self.port.set_sysclk_hz(plan["sysclk_hz"])
        except ValueError as exc:
            raise commands.ProtoError("bad_value", "sysclk_hz", str(exc))
        self.active = config_store.copy_config(cfg)
        self.plan = plan
        self._program()

    def _program(self):
        modulating = False
        for ch in CHANNELS:
            p = self.plan[ch]
            if self.outputs and self.active[ch]["enabled"]:
                self.port.pwm_write(ch, p["div_int"], p["div_frac"], p["top"], p["level"])
                modulating = True
            else:
                self.port.pwm_park(ch)
        self.port.amp_enable(modulating)
        self.port.led(modulating)

    def set_outputs(self, on):
        self.outputs = bool(on)
        self._program()

    def save(self):
        try:
            seq = self.store.save(self.pending)
        except OSError as exc:
            raise commands.ProtoError("flash_error", None, "save failed: %s" % exc)
        self.saved = config_store.copy_config(self.pending)
        return seq

    # --- reporting -----------------------------------------------------------
    def flag_pairs(self):
        return [("active", 1 if self.pending == self.active else 0),
                ("saved", 1 if self.pending == self.saved else 0)]

    def output_pairs(self):
        running = [ch for ch in CHANNELS if self.outputs and self.active[ch]["enabled"]]
        return [("outputs", "on" if self.outputs else "off"),
                ("modulating", ",".join(running) if running else "none")]

    def uptime_ms(self):
        now = self.port.ticks_ms()
        self._uptime_ms += self.port.ticks_diff(now, self._last_ticks)
        self._last_ticks = now
        return self._uptime_ms

    def status_pairs(self):
        sysclk = self.port.sysclk_hz()
        pairs = [("proto", commands.PROTO_VERSION), ("fw", self.FW_VERSION),
                 ("uptime_ms", self.uptime_ms()), ("source", self.source),
                 ("seq", self.store.seq), ("sysclk_hz", sysclk)]
        pairs += self.output_pairs()
        for ch in CHANNELS:
            csr, div_int, div_frac, top, level_a, level_b = self.port.pwm_read(ch)
            cycles16 = ((div_int or 256) * 16 + div_frac) * (top + 1)
            achieved_mhz = (2 * 16000 * sysclk + cycles16) // (2 * cycles16)
            n = top + 1
            running = (csr & 0x0D) == 0x09 and 0 < level_a < n and level_a == level_b
            want = self.active[ch]["f_mhz"] * cycles16 == 16000 * sysclk
            pairs += [(ch + "_running", 1 if running else 0),
                      (ch + "_achieved_hz", commands.fmt_mhz(achieved_mhz) if running else "0"),
                      (ch + "_achieved_duty", commands.fmt_ppm((2 * 1000000 * level_a + n) // (2 * n))
                       if running else "0"),
                      (ch + "_exact", 1 if running and want else 0),
                      (ch + "_div_int", div_int or 256), (ch + "_div_frac", div_frac),
                      (ch + "_top", top), (ch + "_level", level_a)]
        return pairs + self.flag_pairs()
