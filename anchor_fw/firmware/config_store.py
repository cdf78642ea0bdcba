# Anchor configuration record in flash, saved so that a power loss at any point
# leaves either the old or the new record, never a half-written one.
#
# Record (one ASCII line): "MIFLYCFG <version> <seq> <length> <crc32 hex> <json>\n"
# where length and crc32 cover the json body.  Saving writes the record to a
# temporary file, reads it back, then renames it over the live file (atomic on
# littlefs).  Loading takes the live file, else a complete temporary file (a save
# cut between removing and renaming on a filesystem whose rename does not
# replace), else the safe default with every output off.
#
# The json body is written canonically (fixed key order, ", " and ": "
# separators) by hand, so a board and the emulator write identical bytes
# whatever order their dicts keep.  It is read back by a strict parser of its
# own (objects, lower-case keys, integers) rather than json.loads, because
# MicroPython's json accepts trailing commas, leading zeros and missing commas
# or colons; a record is valid only if it holds exactly the known keys with
# values SET would accept (the system clock included).

import os

CFG_NAME = "anchor.cfg"
TMP_NAME = "anchor.tmp"
MAGIC = "MIFLYCFG"
VERSION = 1
MAX_RECORD_BYTES = 1024
CHANNELS = ("h", "v")

F_MIN_MHZ = 100 * 1000            # 100 Hz
F_MAX_MHZ = 1000000 * 1000        # 1 MHz: the level shifter, not the HMC547, limits this
DUTY_MIN_PPM = 50000
DUTY_MAX_PPM = 950000
ANCHOR_ID_MAX = 255

_CRC_TABLE = []
for _i in range(256):
    _c = _i
    for _k in range(8):
        _c = (_c >> 1) ^ 0xEDB88320 if _c & 1 else _c >> 1
    _CRC_TABLE.append(_c)


def crc32(data):
    """CRC-32 (IEEE, as zlib.crc32) of bytes."""
    c = 0xFFFFFFFF
    for b in data:
        c = _CRC_TABLE[(c ^ b) & 0xFF] ^ (c >> 8)
    return c ^ 0xFFFFFFFF


def default_config():
    """The safe default: both channels disabled (outputs parked, amplifiers off)."""
    return {
        "anchor_id": 0,
        "sysclk_hz": 0,
        "h": {"f_mhz": 40000000, "duty_ppm": 500000, "enabled": 0},
        "v": {"f_mhz": 66000000, "duty_ppm": 500000, "enabled": 0},
    }


def copy_config(cfg):
    out = {"anchor_id": cfg["anchor_id"], "sysclk_hz": cfg["sysclk_hz"]}
    for ch in CHANNELS:
        c = cfg[ch]
        out[ch] = {"f_mhz": c["f_mhz"], "duty_ppm": c["duty_ppm"], "enabled": c["enabled"]}
    return out


KEYS = ("anchor_id", "sysclk_hz", "h", "v")
CHANNEL_KEYS = ("f_mhz", "duty_ppm", "enabled")


def sysclk_ok(hz):
    """True for 0 (auto) or a whole-kHz clock within the limits that PLL_SYS makes."""
    # imported here, not at the top: the host tool imports this module for its limits alone
    import pwm_plan
    if hz == 0:
        return True
    return (pwm_plan.SYSCLK_MIN_HZ <= hz <= pwm_plan.SYSCLK_MAX_HZ and hz % 1000 == 0
            and pwm_plan.pll_settings(hz) is not None)


def _int_in(value, lo, hi):
    return isinstance(value, int) and not isinstance(value, bool) and lo <= value <= hi


def check_config(cfg):
    """Return None if cfg is a valid configuration, else the protocol name of the bad field."""
    if not isinstance(cfg, dict):
        return "config"
    for key in sorted(cfg):
        if key not in KEYS:
            return key
    if not _int_in(cfg.get("anchor_id"), 0, ANCHOR_ID_MAX):
        return "anchor_id"
    if not _int_in(cfg.get("sysclk_hz"), 0, 1000000000) or not sysclk_ok(cfg["sysclk_hz"]):
        return "sysclk_hz"
    for ch in CHANNELS:
        c = cfg.get(ch)
        if not isinstance(c, dict):
            return ch + "_f_hz"
        for key in sorted(c):
            if key not in CHANNEL_KEYS:
                return ch + "_" + key
        if not _int_in(c.get("f_mhz"), F_MIN_MHZ, F_MAX_MHZ):
            return ch + "_f_hz"
        if not _int_in(c.get("duty_ppm"), DUTY_MIN_PPM, DUTY_MAX_PPM):
            return ch + "_duty"
        if c.get("enabled") not in (0, 1) or isinstance(c.get("enabled"), bool):
            return ch + "_enabled"
    return None


def canonical_body(cfg):
    """The json text of cfg in the fixed key order (cfg must pass check_config)."""
    parts = []
    for ch in CHANNELS:
        c = cfg[ch]
        parts.append('"%s": {"f_mhz": %d, "duty_ppm": %d, "enabled": %d}' % (
            ch, c["f_mhz"], c["duty_ppm"], c["enabled"]))
    return '{"anchor_id": %d, "sysclk_hz": %d, %s}' % (cfg["anchor_id"], cfg["sysclk_hz"], ", ".join(parts))


def _ws(text, i):
    while i < len(text) and text[i] == " ":
        i += 1
    return i


def _parse_value(text, i, depth):
    # returns (value, next index); raises ValueError on anything but the record's grammar
    i = _ws(text, i)
    if i >= len(text):
        raise ValueError("record body bad")
    c = text[i]
    if c == "{":
        if depth >= 2:
            raise ValueError("record body bad")
        return _parse_object(text, i + 1, depth + 1)
    j = i + 1 if c == "-" else i
    k = j
    while k < len(text) and "0" <= text[k] <= "9":
        k += 1
    digits = text[j:k]
    if not digits or (len(digits) > 1 and digits[0] == "0") or len(digits) > 12:
        raise ValueError("record body bad")
    value = int(digits)
    return (-value if c == "-" else value), k


def _parse_object(text, i, depth):
    out = {}
    i = _ws(text, i)
    if i < len(text) and text[i] == "}":
        return out, i + 1
    while True:
        i = _ws(text, i)
        if i >= len(text) or text[i] != '"':
            raise ValueError("record body bad")
        end = text.find('"', i + 1)
        key = text[i + 1:end] if end > i else ""
        if not key or len(key) > 16:
            raise ValueError("record body bad")
        for ch in key:
            if not ("a" <= ch <= "z" or ch == "_"):
                raise ValueError("record body bad")
        if key in out:
            raise ValueError("record key %s twice" % key)
        i = _ws(text, end + 1)
        if i >= len(text) or text[i] != ":":
            raise ValueError("record body bad")
        out[key], i = _parse_value(text, i + 1, depth)
        i = _ws(text, i)
        if i < len(text) and text[i] == ",":
            i += 1
            continue
        if i < len(text) and text[i] == "}":
            return out, i + 1
        raise ValueError("record body bad")


def parse_body(text):
    """The configuration dict of a record body; ValueError unless it is exactly one object of the grammar."""
    i = _ws(text, 0)
    if i >= len(text) or text[i] != "{":
        raise ValueError("record body bad")
    cfg, i = _parse_value(text, i, 0)
    if _ws(text, i) != len(text):
        raise ValueError("record body bad")
    return cfg


def encode(cfg, seq):
    """Record bytes for cfg (canonical body) with sequence number seq."""
    bad = check_config(cfg)
    if bad is not None:
        raise ValueError(bad)
    body = canonical_body(cfg).encode()
    head = "%s %d %d %d %08x " % (MAGIC, VERSION, seq, len(body), crc32(body))
    return head.encode() + body + b"\n"


def decode(data):
    """(cfg, seq) from record bytes; raises ValueError saying what is wrong."""
    if len(data) > MAX_RECORD_BYTES:
        raise ValueError("record too long")
    for b in data:
        if b > 0x7E or (b < 0x20 and b != 0x0A):
            raise ValueError("record not ASCII")
    text = data.decode()
    if not text.endswith("\n"):
        raise ValueError("record truncated")
    parts = text[:-1].split(" ", 5)
    if len(parts) != 6 or parts[0] != MAGIC:
        raise ValueError("record header bad")
    try:
        version = int(parts[1])
        seq = int(parts[2])
        length = int(parts[3])
        crc = int(parts[4], 16)
    except ValueError:
        raise ValueError("record header bad")
    if version != VERSION:
        raise ValueError("record version %d unsupported" % version)
    body = parts[5].encode()
    if len(body) != length or crc32(body) != crc:
        raise ValueError("record checksum bad")
    cfg = parse_body(parts[5])
    bad = check_config(cfg)
    if bad is not None:
        raise ValueError("record field %s bad" % bad)
    return cfg, seq


class ConfigStore:
    """Load and atomically save the configuration record in the flash filesystem."""

    def __init__(self, cfg_name=CFG_NAME, tmp_name=TMP_NAME):
        self.cfg_name = cfg_name
        self.tmp_name = tmp_name
        self.seq = 0

    def _read(self, name):
        f = open(name, "rb")
        try:
            return f.read(MAX_RECORD_BYTES + 1)
        finally:
            f.close()

    def _exists(self, name):
        try:
            os.stat(name)
            return True
        except OSError:
            return False

    def load(self):
        """(cfg, source, detail): source is flash, flash_recovered, default or default_corrupt."""
        problems = []
        for name, source in ((self.cfg_name, "flash"), (self.tmp_name, "flash_recovered")):
            if not self._exists(name):
                continue
            try:
                cfg, seq = decode(self._read(name))
            except (OSError, ValueError) as exc:
                problems.append("%s: %s" % (name, exc))
                continue
            self.seq = seq
            return cfg, source, "; ".join(problems)
        if problems:
            return default_config(), "default_corrupt", "; ".join(problems)
        return default_config(), "default", "no saved configuration"

    def save(self, cfg):
        """Persist cfg; returns its sequence number. Raises OSError if the flash fails."""
        bad = check_config(cfg)
        if bad is not None:
            raise ValueError(bad)
        seq = self.seq + 1
        record = encode(cfg, seq)
        f = open(self.tmp_name, "wb")
        try:
            f.write(record)
            f.flush()
        finally:
            f.close()
        _sync()
        if self._read(self.tmp_name) != record:
            raise OSError("flash read-back mismatch")
        try:
            os.rename(self.tmp_name, self.cfg_name)
        except OSError:
            # Filesystems whose rename does not replace: the complete temporary
            # file is what load() falls back to if power fails right here.
            os.remove(self.cfg_name)
            os.rename(self.tmp_name, self.cfg_name)
        _sync()
        self.seq = seq
        return seq


def _sync():
    sync = getattr(os, "sync", None)
    if sync is not None:
        sync()
