# Boot entry of the MiFly anchor: load the saved configuration, start the PWM
# outputs and answer the line protocol on USB CDC (sys.stdin / sys.stdout).
# Ctrl-C (0x03) still interrupts into the REPL, which is how mpremote takes over.

import sys
import time

import machine

import anchor_app
import config_store
import port


def run():
    app = anchor_app.AnchorApp(port.Port(machine, time), config_store.ConfigStore())
    app.boot(sys.stdout.write)
    stream = getattr(sys.stdin, "buffer", sys.stdin)
    app.serve(stream.read, sys.stdout.write)


run()
