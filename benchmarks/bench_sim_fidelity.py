"""The demo re-measured with each receiver/channel effect of the simulator switched on, and with all of them.

Effects (hw_docs/simulator.md §10): the assumed IF chain (high-pass, anti-alias low-pass, VCO phase noise), the
other radar's chirps (via the anchor and a 30 dB direct coupling; needs the IF chain), and a floor 1.2 m below
the anchor (6 dB per reflection). The same six demo flights, seeds and localizers as ``mifly demo``; only the
simulated physics changes. Prints, per variant, both methods' 3D p10/p50/p90 on their common fixes, each
method's acceptance, and the time the simulation took relative to the plain one.

    .venv/bin/python benchmarks/bench_sim_fidelity.py [--seed 0] [--only plain,all]
"""
from __future__ import annotations

import argparse
import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import time  # noqa: E402

from mifly.offline.demo import run_demo  # noqa: E402
from mifly.sim import demo_scenarios  # noqa: E402
from mifly.sim.scenario import REALISTIC_IF_CHAIN, realistic_fidelity  # noqa: E402

VARIANTS = {
    "plain": lambda s: s,
    "if-chain": lambda s: s.with_(if_chain=REALISTIC_IF_CHAIN),
    "interference": lambda s: realistic_fidelity(s, multipath=False),
    "multipath": lambda s: realistic_fidelity(s, if_chain=False, interference=False),
    "all": lambda s: realistic_fidelity(s),
}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--only", default=",".join(VARIANTS), help="comma-separated variants: " + ", ".join(VARIANTS))
    args = ap.parse_args()
    names = [n.strip() for n in args.only.split(",") if n.strip()]
    unknown = [n for n in names if n not in VARIANTS]
    if unknown:
        ap.error(f"unknown variant(s) {unknown}; choose from {list(VARIANTS)}")
    print(f"{'variant':13s} {'pairs':>5s} {'common':>6s} {'ours':>5s} {'base':>5s}   "
          f"ours 3D p10/p50/p90 cm   baseline 3D p10/p50/p90 cm   time")
    t_plain = None
    for name in names:
        flights = [(n, VARIANTS[name](sc), tr) for n, sc, tr in demo_scenarios(args.seed)]
        t0 = time.perf_counter()
        r = run_demo(args.seed, flights=flights)
        dt = time.perf_counter() - t0
        t_plain = dt if name == "plain" else t_plain
        fmt = lambda m: " / ".join(f"{r.tables[m]['3d'][k] * 100:.1f}" for k in ("p10", "p50", "p90"))  # noqa
        rel = f"{dt / t_plain:.2f}× plain" if t_plain else f"{dt:.1f} s"
        print(f"{name:13s} {r.pairs:5d} {r.fixes:6d} {r.accepted['mifly']:5d} {r.accepted['baseline']:5d}   "
              f"{fmt('mifly'):22s}   {fmt('baseline'):26s}   {rel}", flush=True)


if __name__ == "__main__":
    main()
