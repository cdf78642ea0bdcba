"""YAML form of an anchor's configuration: ``settings`` (what ``apply`` writes) apart from ``status`` (what was
observed), with provenance (where and when it was read, by which tool and protocol version).

Schema (version 1)::

    anchor_protocol_version: 1
    source: {port: /dev/ttyACM0, uid: e6614103e7452d2f, dumped_at: "2026-12-12T05:30:00Z", tool: "mifly 0.1.0"}
    settings:
      anchor_id: 1
      sysclk_hz: auto            # or a clock in Hz the RP2040 PLL can make
      channels:
        H: {f_hz: 40000, duty: 0.5, enabled: true}
        V: {f_hz: 80000, duty: 0.5, enabled: true}
    status:                      # informational; apply ignores it
      firmware: 1.0.0
      config_source: flash
      outputs: "on"
      sysclk_hz: 124800000
      saved: true
      active: true
      uptime_ms: 5021
      channels:
        H: {running: true, achieved_hz: 40000.0, achieved_duty: 0.5, exact: true}
        V: {running: true, achieved_hz: 80000.0, achieved_duty: 0.5, exact: true}
"""
from __future__ import annotations

import datetime as _dt

import yaml

from anchor_fw.client import CHANNELS, PROTO_VERSION, AnchorSettings, ChannelSettings

SCHEMA_VERSION = 1


def _flag(text: str | None) -> bool:
    return text == "1"


def _number(text, kind=float):
    """A STATUS field as a number, or None when the anchor sent something else (device text never raises)."""
    try:
        return kind(text)
    except (TypeError, ValueError):
        return None


def dump_document(settings: AnchorSettings, status: dict[str, str], identity: dict[str, str], *, port: str,
                  tool: str, now: _dt.datetime | None = None) -> dict:
    """The YAML document (as plain data) for an anchor read through GET, STATUS and ID."""
    now = now or _dt.datetime.now(_dt.timezone.utc)
    chans_status = status_channels(status)
    return {
        "anchor_protocol_version": _number(identity.get("proto", PROTO_VERSION), int),
        "source": {"port": port, "uid": identity.get("uid"),
                   "dumped_at": now.astimezone(_dt.timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ"), "tool": tool},
        "settings": settings_to_data(settings),
        "status": {"firmware": identity.get("fw"), "config_source": status.get("source"),
                   "outputs": status.get("outputs"), "sysclk_hz": _number(status.get("sysclk_hz"), int),
                   "saved": _flag(status.get("saved")), "active": _flag(status.get("active")),
                   "uptime_ms": _number(status.get("uptime_ms"), int), "channels": chans_status},
    }


def status_channels(status: dict[str, str]) -> dict:
    """{"H"|"V": {running, achieved_hz, achieved_duty, exact}} from a STATUS reply (typed; None if garbled)."""
    out = {}
    for ch in CHANNELS:
        n = ch.lower()
        out[ch] = {"running": _flag(status.get(f"{n}_running")),
                   "achieved_hz": _number(status.get(f"{n}_achieved_hz")),
                   "achieved_duty": _number(status.get(f"{n}_achieved_duty")),
                   "exact": _flag(status.get(f"{n}_exact"))}
    return out


def settings_to_data(settings: AnchorSettings) -> dict:
    return {"anchor_id": settings.anchor_id,
            "sysclk_hz": "auto" if settings.sysclk_hz == 0 else settings.sysclk_hz,
            "channels": {ch: {"f_hz": _num(c.f_hz), "duty": c.duty, "enabled": c.enabled}
                         for ch, c in sorted(settings.channels.items())}}


def _num(x: float):
    return int(x) if float(x).is_integer() else float(x)


def dumps(document: dict) -> str:
    return yaml.safe_dump(document, sort_keys=False, default_flow_style=False)


def settings_from_data(data) -> AnchorSettings:
    """AnchorSettings from a loaded YAML document (only its ``settings``); ValueError naming the bad key path."""
    if not isinstance(data, dict):
        raise ValueError("anchor YAML must be a mapping with a 'settings' key")
    version = data.get("anchor_protocol_version", SCHEMA_VERSION)
    if version != SCHEMA_VERSION:
        raise ValueError(f"anchor_protocol_version {version!r} is not supported (this tool reads {SCHEMA_VERSION})")
    s = data.get("settings")
    if not isinstance(s, dict):
        raise ValueError("settings: missing or not a mapping")
    unknown = set(s) - {"anchor_id", "sysclk_hz", "channels"}
    if unknown:
        raise ValueError(f"settings: unknown key(s) {sorted(unknown)}")
    anchor_id = s.get("anchor_id", 0)
    if isinstance(anchor_id, bool) or not isinstance(anchor_id, int):
        raise ValueError(f"settings.anchor_id must be an integer, got {anchor_id!r}")
    sysclk = s.get("sysclk_hz", "auto")
    if sysclk == "auto":
        sysclk = 0
    elif isinstance(sysclk, bool) or not isinstance(sysclk, int) or sysclk <= 0:
        raise ValueError(f"settings.sysclk_hz must be 'auto' or a clock in Hz, got {sysclk!r}")
    chans = s.get("channels")
    if not isinstance(chans, dict) or not chans:
        raise ValueError("settings.channels: missing or empty (give H and/or V)")
    channels = {}
    for ch, c in chans.items():
        if ch not in CHANNELS:
            raise ValueError(f"settings.channels.{ch}: unknown channel (H or V)")
        if not isinstance(c, dict):
            raise ValueError(f"settings.channels.{ch} must be a mapping with f_hz, duty, enabled")
        unknown = set(c) - {"f_hz", "duty", "enabled"}
        if unknown:
            raise ValueError(f"settings.channels.{ch}: unknown key(s) {sorted(unknown)}")
        if "f_hz" not in c:
            raise ValueError(f"settings.channels.{ch}.f_hz is required")
        f_hz, duty, enabled = c["f_hz"], c.get("duty", 0.5), c.get("enabled", True)
        for key, value in (("f_hz", f_hz), ("duty", duty)):
            if isinstance(value, bool) or not isinstance(value, (int, float)):
                raise ValueError(f"settings.channels.{ch}.{key} must be a number, got {value!r}")
        if not isinstance(enabled, bool):
            raise ValueError(f"settings.channels.{ch}.enabled must be true or false, got {enabled!r}")
        channels[ch] = ChannelSettings(f_hz=float(f_hz), duty=float(duty), enabled=enabled)
    settings = AnchorSettings(anchor_id=anchor_id, sysclk_hz=sysclk, channels=channels)
    try:
        settings.validate()
    except ValueError as exc:
        raise ValueError(f"settings: {exc}") from None
    return settings


def loads(text: str) -> AnchorSettings:
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        raise ValueError(f"not valid YAML: {str(exc).splitlines()[0]}") from None
    return settings_from_data(data)
