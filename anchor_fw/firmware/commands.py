# Line protocol of the MiFly anchor (version 1): parsing requests, formatting
# replies, and the command table.  The command handlers act on an AnchorApp.
#
# Request:  [req=<id>] VERB [key=value ...]          (ASCII, one line)
# Reply:    OK [req=<id>] key=value ...
#           ERR [req=<id>] code=<code> [field=<key>] msg=<text to end of line>
# Every non-blank request line gets exactly one reply line.

import config_store
import pwm_plan

PROTO_VERSION = 1
MAX_LINE = 200
MAX_REQ_ID = 24
_REQ_CHARS = "abcdefghijklmnopqrstuvwxyzABCDEFGHIJKLMNOPQRSTUVWXYZ0123456789_.:-"

SYSCLK_MIN_HZ = pwm_plan.SYSCLK_MIN_HZ
SYSCLK_MAX_HZ = pwm_plan.SYSCLK_MAX_HZ


class ProtoError(Exception):
    """A request the anchor refuses: code (protocol error code), field at fault, message."""

    def __init__(self, code, field=None, msg=""):
        super().__init__(msg)
        self.code = code
        self.field = field
        self.msg = msg


# --- values ----------------------------------------------------------------

def parse_fixed(field, text, decimals):
    """Non-negative decimal text with up to `decimals` decimals -> int scaled by 10**decimals."""
    whole, sep, frac = text, "", ""
    if "." in text:
        parts = text.split(".")
        if len(parts) != 2:
            raise ProtoError("bad_value", field, "not a decimal number: " + text)
        whole, frac = parts
        sep = "."
    if (not whole and not frac) or (whole and not whole.isdigit()) or (frac and not frac.isdigit()) \
            or (sep and not frac) or len(whole) > 12:
        raise ProtoError("bad_value", field, "not a decimal number: " + text)
    if len(frac) > decimals:
        raise ProtoError("bad_value", field, "at most %d decimals" % decimals)
    scale = 1
    for _ in range(decimals):
        scale *= 10
    value = int(whole or "0") * scale
    if frac:
        value += int(frac) * (scale // _pow10(len(frac)))
    return value


def _pow10(n):
    out = 1
    for _ in range(n):
        out *= 10
    return out


def parse_f_mhz(field, text):
    mhz = parse_fixed(field, text, 3)
    if not (config_store.F_MIN_MHZ <= mhz <= config_store.F_MAX_MHZ):
        raise ProtoError("bad_value", field, "must be %s..%s Hz" % (
            fmt_mhz(config_store.F_MIN_MHZ), fmt_mhz(config_store.F_MAX_MHZ)))
    return mhz


def parse_duty_ppm(field, text):
    ppm = parse_fixed(field, text, 6)
    if not (config_store.DUTY_MIN_PPM <= ppm <= config_store.DUTY_MAX_PPM):
        raise ProtoError("bad_value", field, "must be %s..%s" % (
            fmt_ppm(config_store.DUTY_MIN_PPM), fmt_ppm(config_store.DUTY_MAX_PPM)))
    return ppm


def parse_flag(field, text):
    t = text.lower()
    if t in ("1", "on", "true", "yes"):
        return 1
    if t in ("0", "off", "false", "no"):
        return 0
    raise ProtoError("bad_value", field, "must be 0 or 1")


def parse_int(field, text, lo, hi):
    if not text.isdigit() or len(text) > 12:
        raise ProtoError("bad_value", field, "must be an integer %d..%d" % (lo, hi))
    v = int(text)
    if not (lo <= v <= hi):
        raise ProtoError("bad_value", field, "must be an integer %d..%d" % (lo, hi))
    return v


def parse_sysclk(field, text):
    if text.lower() == "auto":
        return 0
    hz = parse_int(field, text, SYSCLK_MIN_HZ, SYSCLK_MAX_HZ)
    if not config_store.sysclk_ok(hz):
        raise ProtoError("bad_value", field, "the RP2040 PLL cannot make %d Hz" % hz)
    return hz


def fmt_mhz(mhz):
    if mhz % 1000 == 0:
        return "%d" % (mhz // 1000)
    return "%d.%03d" % (mhz // 1000, mhz % 1000)


def fmt_ppm(ppm):
    return "%d.%06d" % (ppm // 1000000, ppm % 1000000)


def fmt_sysclk(hz):
    return "auto" if hz == 0 else "%d" % hz


# --- lines -----------------------------------------------------------------

def _valid_req(text):
    if not text or len(text) > MAX_REQ_ID:
        return False
    for c in text:
        if c not in _REQ_CHARS:
            return False
    return True


def split_req(text):
    """(req id or None, remaining tokens). Raises ProtoError(bad_syntax, req)."""
    req = None
    rest = []
    for tok in text.split():
        if tok[:4].lower() == "req=":
            value = tok[4:]
            if req is not None or not _valid_req(value):
                raise ProtoError("bad_syntax", "req", "req must be 1..%d of [A-Za-z0-9_.:-], once" % MAX_REQ_ID)
            req = value
        else:
            rest.append(tok)
    return req, rest


def parse_tokens(tokens):
    """(VERB, {key: value}) from the tokens after the request id."""
    if not tokens:
        raise ProtoError("bad_syntax", None, "missing command")
    verb = tokens[0]
    if "=" in verb:
        raise ProtoError("bad_syntax", None, "a line starts with a command, got " + verb)
    args = {}
    for tok in tokens[1:]:
        if "=" not in tok:
            raise ProtoError("bad_syntax", None, "expected key=value, got " + tok)
        key, value = tok.split("=", 1)
        key = key.lower()
        if not key:
            raise ProtoError("bad_syntax", None, "empty key in " + tok)
        if key in args:
            raise ProtoError("bad_syntax", key, "given twice")
        args[key] = value
    return verb.upper(), args


def format_ok(req, pairs):
    out = "OK"
    if req is not None:
        out += " req=" + req
    for key, value in pairs:
        out += " %s=%s" % (key, value)
    return out + "\n"


def format_err(req, code, field, msg):
    out = "ERR"
    if req is not None:
        out += " req=" + req
    out += " code=" + code
    if field:
        out += " field=" + clean_text(field)
    return out + " msg=" + clean_text(msg) + "\n"


def clean_text(text):
    # Replies stay one printable ASCII line whatever text ends up in them.
    out = []
    for c in str(text)[:120]:
        out.append(c if " " <= c <= "~" else "?")
    return "".join(out)


# --- handlers ----------------------------------------------------------------

SET_FIELDS = ("anchor_id", "sysclk_hz", "h_f_hz", "h_duty", "h_enabled",
              "v_f_hz", "v_duty", "v_enabled", "apply")


def _no_args(args):
    # sorted: dict order differs between MicroPython and CPython, the reply must not
    for key in sorted(args):
        raise ProtoError("unknown_field", key, "this command takes no arguments")


def cmd_id(app, args):
    _no_args(args)
    return [("proto", PROTO_VERSION), ("fw", app.FW_VERSION), ("board", "rp2040"),
            ("uid", app.port.unique_id_hex()), ("anchor_id", app.pending["anchor_id"]),
            ("channels", "h,v")]


def config_pairs(cfg):
    pairs = [("anchor_id", cfg["anchor_id"]), ("sysclk_hz", fmt_sysclk(cfg["sysclk_hz"]))]
    for ch in config_store.CHANNELS:
        c = cfg[ch]
        pairs.append((ch + "_f_hz", fmt_mhz(c["f_mhz"])))
        pairs.append((ch + "_duty", fmt_ppm(c["duty_ppm"])))
        pairs.append((ch + "_enabled", c["enabled"]))
    return pairs


def cmd_get(app, args):
    _no_args(args)
    return config_pairs(app.pending) + app.flag_pairs()


def cmd_set(app, args):
    if not args or (len(args) == 1 and "apply" in args):
        raise ProtoError("bad_syntax", None, "SET needs at least one of " + ",".join(SET_FIELDS[:-1]))
    for key in sorted(args):
        if key not in SET_FIELDS:
            raise ProtoError("unknown_field", key, "SET takes " + ",".join(SET_FIELDS))
    cand = config_store.copy_config(app.pending)
    for key in SET_FIELDS:
        if key not in args:
            continue
        text = args[key]
        if key == "anchor_id":
            cand["anchor_id"] = parse_int(key, text, 0, config_store.ANCHOR_ID_MAX)
        elif key == "sysclk_hz":
            cand["sysclk_hz"] = parse_sysclk(key, text)
        elif key.endswith("_f_hz"):
            cand[key[0]]["f_mhz"] = parse_f_mhz(key, text)
        elif key.endswith("_duty"):
            cand[key[0]]["duty_ppm"] = parse_duty_ppm(key, text)
        elif key.endswith("_enabled"):
            cand[key[0]]["enabled"] = parse_flag(key, text)
    do_apply = parse_flag("apply", args["apply"]) if "apply" in args else 1
    plan = app.plan_config(cand)          # raises before anything changes
    if do_apply:
        app.apply_config(cand, plan)
    app.pending = cand
    return plan_pairs(plan) + app.output_pairs() + app.flag_pairs()


def plan_pairs(plan):
    pairs = [("sysclk_hz", plan["sysclk_hz"])]
    for ch in config_store.CHANNELS:
        p = plan[ch]
        pairs.append((ch + "_achieved_hz", fmt_mhz(p["achieved_mhz"])))
        pairs.append((ch + "_exact", 1 if p["exact"] else 0))
    return pairs


def cmd_apply(app, args):
    _no_args(args)
    plan = app.plan_config(app.pending)
    app.apply_config(app.pending, plan)
    return plan_pairs(plan) + app.output_pairs() + app.flag_pairs()


def cmd_save(app, args):
    _no_args(args)
    seq = app.save()
    return [("seq", seq)] + app.flag_pairs()


def cmd_enable(app, args):
    _no_args(args)
    app.set_outputs(True)
    return app.output_pairs()


def cmd_disable(app, args):
    _no_args(args)
    app.set_outputs(False)
    return app.output_pairs()


def cmd_status(app, args):
    _no_args(args)
    return app.status_pairs()


def cmd_reboot(app, args):
    _no_args(args)
    app.reboot_requested = True
    return [("rebooting", 1), ("unsaved", 0 if app.pending == app.saved else 1)]


def cmd_help(app, args):
    _no_args(args)
    return [("proto", PROTO_VERSION), ("cmds", ",".join(sorted(HANDLERS))),
            ("set_fields", ",".join(SET_FIELDS))]


HANDLERS = {
    "ID": cmd_id,
    "GET": cmd_get,
    "SET": cmd_set,
    "APPLY": cmd_apply,
    "SAVE": cmd_save,
    "ENABLE": cmd_enable,
    "DISABLE": cmd_disable,
    "STATUS": cmd_status,
    "REBOOT": cmd_reboot,
    "HELP": cmd_help,
}


def dispatch(app, text):
    """Reply line (str ending in newline) for one request line (printable ASCII str)."""
    req = None
    try:
        req, tokens = split_req(text)
        verb, args = parse_tokens(tokens)
        handler = HANDLERS.get(verb)
        if handler is None:
            raise ProtoError("unknown_command", None, "unknown command " + verb + "; try HELP")
        return format_ok(req, handler(app, args))
    except ProtoError as exc:
        return format_err(req, exc.code, exc.field, exc.msg)
