"""The firmware under real MicroPython (its WebAssembly port, run by node) answers exactly as under the emulator.

Needs ``node`` and the npm package ``@micropython/micropython-webassembly-pyscript``; point
``MIFLY_MICROPYTHON_WASM`` at the package directory (the one holding ``micropython.mjs``). Without them the test is
skipped: the syntax-tree and mpy-cross checks of test_anchor_fw_firmware.py still run.
"""
import json
import os
import random
import shutil
import subprocess
from pathlib import Path

import pytest

from anchor_fw.emulator import FIRMWARE_DIR, load_firmware
from anchor_fw.fake_machine import FakeFlash, FakeMachine, FakeTime

WASM_DIR = os.environ.get("MIFLY_MICROPYTHON_WASM", "")
NODE = shutil.which("node")
pytestmark = pytest.mark.skipif(not (NODE and WASM_DIR and (Path(WASM_DIR) / "micropython.mjs").is_file()),
                                reason="node + MIFLY_MICROPYTHON_WASM (MicroPython WebAssembly port) not available")

# A minimal `machine`/`time` written in MicroPython itself: registers in a dict, as the board's memory would hold them.
MP_HARNESS = r'''
import sys
class _Mem:
    def __init__(self):
        self.r = {}
    def __getitem__(self, a):
        return self.r.get(a, 0x10 if 0x40050000 <= a < 0x400500A0 and (a - 0x40050000) % 0x14 == 4 else
                          (0xFFFF if 0x40050000 <= a < 0x400500A0 and (a - 0x40050000) % 0x14 == 0x10 else 0))
    def __setitem__(self, a, v):
        self.r[a] = v & 0xFFFFFFFF
class _Pin:
    IN = 0
    OUT = 1
    def __init__(self, n, mode=-1, pull=-1, value=None):
        self.v = value or 0
    def value(self, v=None):
        if v is None:
            return self.v
        self.v = v
class _Machine:
    Pin = _Pin
    def __init__(self):
        self.mem32 = _Mem()
        self.f = 125000000
    def freq(self, hz=None):
        if hz is None:
            return self.f
        self.f = hz
    def unique_id(self):
        return b"\xe6\x61\x41\x03\xe7\x45\x2d\x2f"
    def reset(self):
        raise SystemExit
class _Time:
    def ticks_ms(self):
        return 0
    def ticks_diff(self, a, b):
        return a - b
    def sleep_ms(self, ms):
        pass
sys.modules["machine"] = _Machine()
sys.modules["time"] = _Time()
import json, anchor_app, config_store, port, pwm_plan
def boot():
    m = _Machine()
    app = anchor_app.AnchorApp(port.Port(m, _Time()), config_store.ConfigStore())
    out = []
    app.boot(out.append)
    return app, out
result = {"clk": [pwm_plan.choose_sysclk(fs) for fs in ([40000, 50000, 60000, 80000, 100000], [40000, 66000],
                                                         [40001.0, 66667.0])]}
app, result["boot1"] = boot()
replies = []
for line in json.loads(open("lines.json").read()):
    r = app.handle_line(line.encode())
    if r is not None:
        replies.append(r)
result["replies"] = replies
result["boot2"] = boot()[1]
print("RESULT" + json.dumps(result))
'''

NODE_RUNNER = r'''
import fs from "fs";
const { loadMicroPython } = await import(process.argv[2]);
const out = [];
const mp = await loadMicroPython({ stdout: (s) => out.push(s), stderr: (s) => out.push("STDERR " + s) });
mp.FS.mkdir("/fw"); mp.FS.chdir("/fw");
for (const f of JSON.parse(process.argv[3])) mp.FS.writeFile("/fw/" + f.split("/").pop(), fs.readFileSync(f));
mp.FS.writeFile("/fw/lines.json", fs.readFileSync(process.argv[4]));
try { mp.runPython("import sys\nsys.path.insert(0, '/fw')\n" + fs.readFileSync(process.argv[5], "utf8")); }
catch (e) { out.push("EXC " + e.message); }
console.log(out.join("\n"));
'''

FIXED_LINES = [
    "req=1 ID", "req=2 GET", "req=3 SET h_f_hz=60000 v_f_hz=100000 h_enabled=1 v_enabled=1", "req=4 ENABLE",
    "req=5 STATUS", "req=6 SET h_duty=1.5", "req=7 SET h_f_hz=12.3456", "req=8 SET sysclk_hz=124999000",
    "req=9 SAVE", "req=10 SET h_f_hz=66000.5 v_f_hz=40000 apply=0", "req=11 APPLY", "req=12 STATUS", "HELP",
    "req=14 FOO", "req=bad! ID", "SET colour=red", "SET h_f_hz=1 h_f_hz=2", "x" * 250, "GET \x01",
    "req=15 SET h_f_hz=123.4 sysclk_hz=120000000 h_duty=0.3", "req=16 STATUS", "req=17 DISABLE", "req=18 STATUS",
    "req=19 SET anchor_id=9 v_f_hz=40000 h_f_hz=66000 sysclk_hz=auto", "req=20 SAVE", "   ",
]


def _random_lines(seed, n):
    rng = random.Random(seed)
    words = ["ID", "GET", "SET", "APPLY", "SAVE", "STATUS", "ENABLE", "DISABLE", "HELP", "set", "req=7", "req=",
             "h_f_hz=50000", "v_f_hz=66000.25", "h_duty=0.3", "v_duty=0.05", "apply=0", "h_enabled=on",
             "v_enabled=2", "sysclk_hz=auto", "sysclk_hz=132000000", "anchor_id=255", "anchor_id=256", "=", "a=b",
             "h_f_hz=.5", "h_f_hz=5.", "h_f_hz=1000000.000", "h_f_hz=1000000.001", "h_duty=0.9500001"]
    lines = []
    for _ in range(n):
        if rng.random() < 0.2:
            lines.append("".join(chr(rng.randint(0x20, 0x7E)) for _ in range(rng.randint(1, 30))))
        else:
            lines.append(" ".join(rng.choice(words) for _ in range(rng.randint(1, 6))))
    return lines


def _cpython(lines, flash_dir):
    def boot():
        m, t = FakeMachine(), FakeTime(monotonic_fn=lambda: 0.0)
        fw = load_firmware(m, t, FakeFlash(flash_dir))
        app = fw["anchor_app"].AnchorApp(fw["port"].Port(m, t), fw["config_store"].ConfigStore())
        out = []
        app.boot(out.append)
        return app, out, fw
    app, boot1, fw = boot()
    clk = [fw["pwm_plan"].choose_sysclk(fs) for fs in ([40000, 50000, 60000, 80000, 100000], [40000, 66000],
                                                        [40001.0, 66667.0])]
    replies = [r for r in (app.handle_line(line.encode("latin-1")) for line in lines) if r is not None]
    return {"clk": clk, "boot1": boot1, "replies": replies, "boot2": boot()[1]}


def _micropython(lines, tmp_path):
    (tmp_path / "lines.json").write_text(json.dumps(lines))
    (tmp_path / "harness.py").write_text(MP_HARNESS)
    (tmp_path / "run.mjs").write_text(NODE_RUNNER)
    files = [str(FIRMWARE_DIR / f"{n}.py") for n in ("pwm_plan", "config_store", "commands", "port", "anchor_app")]
    module_url = (Path(WASM_DIR) / "micropython.mjs").resolve().as_uri()
    proc = subprocess.run([NODE, str(tmp_path / "run.mjs"), module_url, json.dumps(files),
                           str(tmp_path / "lines.json"), str(tmp_path / "harness.py")],
                          capture_output=True, text=True, timeout=120)
    text = proc.stdout
    assert "RESULT" in text, text + proc.stderr
    return json.loads(text[text.index("RESULT") + len("RESULT"):].splitlines()[0])


@pytest.mark.parametrize("seed", [None, 1, 2])
def test_micropython_and_emulator_give_the_same_replies(tmp_path, seed):
    lines = FIXED_LINES if seed is None else _random_lines(seed, 300)
    mp = _micropython(lines, tmp_path)
    cp = _cpython(lines, tmp_path / "flash")
    assert mp["clk"] == cp["clk"] == [124_800_000, 118_800_000, mp["clk"][2]]
    assert mp["boot1"] == cp["boot1"]
    assert len(mp["replies"]) == len(cp["replies"]) == sum(1 for line in lines if line.strip())
    for line, a, b in zip([x for x in lines if x.strip()], mp["replies"], cp["replies"]):
        assert a == b, line
        assert "code=internal" not in a, line
    assert mp["boot2"] == cp["boot2"]


# Config records under MicroPython: its json would take these bodies, the firmware's own parser must not; and the
# canonical record bytes must be the emulator's, whatever order MicroPython's dicts keep.
MP_RECORDS = r'''
import sys, json
sys.path.insert(0, "/fw")
import config_store
cases = json.loads(open("lines.json").read())
out = {"decode": [], "encode": []}
for body in cases["bodies"]:
    rec = b"MIFLYCFG 1 1 %d %08x " % (len(body), config_store.crc32(body.encode())) + body.encode() + b"\n"
    try:
        cfg, seq = config_store.decode(rec)
        out["decode"].append("ok " + config_store.canonical_body(cfg))
    except ValueError as exc:
        out["decode"].append("err")
for cfg in cases["configs"]:
    scrambled = {}
    for key in ("v", "sysclk_hz", "h", "anchor_id"):
        v = cfg[key]
        scrambled[key] = dict((k, v[k]) for k in ("enabled", "duty_ppm", "f_mhz")) if isinstance(v, dict) else v
    out["encode"].append(config_store.encode(scrambled, 7).decode())
print("RESULT" + json.dumps(out))
'''


def test_micropython_reads_and_writes_records_like_the_emulator(tmp_path):
    good = ('{"anchor_id": 1, "sysclk_hz": 0, "h": {"f_mhz": 40000000, "duty_ppm": 500000, "enabled": 1}, '
            '"v": {"f_mhz": 66000000, "duty_ppm": 500000, "enabled": 1}}')
    bad = [good[:-1] + ", }", good.replace('"anchor_id": 1', '"anchor_id": 01'),
           good.replace('"anchor_id": 1, ', '"anchor_id": 1 '), good.replace('"anchor_id": 1', '"anchor_id" 1'),
           good.replace('"sysclk_hz": 0', '"sysclk_hz": 200000000'),
           good.replace('"sysclk_hz": 0', '"sysclk_hz": 125000500'),
           good.replace('"f_mhz": 40000000, ', '"f_mhz": 40000000 ')]
    shuffled = good.replace('"anchor_id": 1, "sysclk_hz": 0', '"sysclk_hz": 120000000, "anchor_id": 1')
    configs = [{"anchor_id": 3, "sysclk_hz": 120000000, "h": {"f_mhz": 40000000, "duty_ppm": 300000, "enabled": 1},
                "v": {"f_mhz": 66000500, "duty_ppm": 500000, "enabled": 0}}]
    (tmp_path / "lines.json").write_text(json.dumps({"bodies": [good, shuffled] + bad, "configs": configs}))
    (tmp_path / "harness.py").write_text(MP_RECORDS)
    (tmp_path / "run.mjs").write_text(NODE_RUNNER)
    files = [str(FIRMWARE_DIR / f"{n}.py") for n in ("pwm_plan", "config_store")]
    module_url = (Path(WASM_DIR) / "micropython.mjs").resolve().as_uri()
    proc = subprocess.run([NODE, str(tmp_path / "run.mjs"), module_url, json.dumps(files),
                           str(tmp_path / "lines.json"), str(tmp_path / "harness.py")],
                          capture_output=True, text=True, timeout=120)
    assert "RESULT" in proc.stdout, proc.stdout + proc.stderr
    mp = json.loads(proc.stdout[proc.stdout.index("RESULT") + 6:].splitlines()[0])
    store = load_firmware(FakeMachine(), FakeTime(monotonic_fn=lambda: 0.0), FakeFlash(tmp_path / "f"))["config_store"]
    assert mp["decode"][0] == "ok " + good
    assert mp["decode"][1].startswith("ok ") and '"sysclk_hz": 120000000' in mp["decode"][1]
    assert mp["decode"][2:] == ["err"] * len(bad)
    assert mp["encode"] == [store.encode(configs[0], 7).decode()]
