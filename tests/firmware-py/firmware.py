#!/usr/bin/env python3
"""A balance-and-platform firmware for tether, written from
firmware-proto/WIRE-FORMAT.md alone (see README.md).

  firmware.py check VECTORS      run every test vector; exit 1 on a mismatch
  firmware.py serve [options]    a balance and a platform on two ptys
"""

import argparse
import json
import math
import os
import random
import select
import signal
import sys
import time
import tty

import wire
from wire import f32


# --- check -------------------------------------------------------------

def normalise(value):
    """JSON-shaped values with floats rounded to f32, for comparison."""
    if isinstance(value, float):
        return f32(value)
    if isinstance(value, list):
        return [normalise(v) for v in value]
    if isinstance(value, dict):
        return {k: normalise(v) for k, v in value.items()}
    return value


def parse_hex(text):
    return bytes(int(b, 16) for b in text.split())


def check(path):
    lines = open(path).read().splitlines()
    failures, counts = [], dict(frames=0, can=0, streams=0, latch=0)
    header = {}
    description, message, stream, latch, sample = None, None, None, None, None

    def fail(what):
        failures.append("%s: %s" % (description, what))

    for line in lines:
        if line.startswith("# "):
            description = line[2:]
            continue
        if not line or line.startswith("#"):
            continue
        if line.startswith("tick ") or line.startswith("receive "):
            key, _, rest = line.partition(" ")
        else:
            key, _, rest = line.partition(": ")
        if key in ("protocol_version", "max_frame_len"):
            header[key] = int(rest)
        elif key == "message":
            pass
        elif key == "json":
            message = json.loads(rest)
            sample = message.get("BalanceSample") if isinstance(message, dict) else None
        elif key == "frame":
            counts["frames"] += 1
            expected = parse_hex(rest)
            if wire.frame(message) != expected:
                fail("encoded %s, expected %s" % (wire.frame(message).hex(" "), rest))
            outcomes = list(wire.Receiver().feed(expected))
            if len(outcomes) != 1 or outcomes[0][0] != "message":
                fail("not accepted: %r" % (outcomes,))
            elif normalise(outcomes[0][1]) != normalise(message):
                fail("decoded %r" % (outcomes[0][1],))
        elif key.startswith("can_fd 0x") or key.startswith("can_classic 0x"):
            counts["can"] += 1
            can_id = int(key.split("0x")[1], 16)
            data = parse_hex(rest)
            if sample is not None and key.startswith("can_fd"):
                ok = can_id == 0x100 and wire.can_fd_sample(sample) == data
            elif sample is not None:
                part = can_id - 0x100
                ok = 0 <= part <= 2 and wire.can_classic_sample(sample)[part] == data
            else:
                ok = wire.can_fd_message(message) == (can_id, data)
            if not ok:
                fail("CAN %s" % key)
        elif key == "stream":
            stream = parse_hex(rest)
        elif key == "yields":
            counts["streams"] += 1
            got = []
            for kind, value in wire.Receiver().feed(stream):
                got.append({"message": value} if kind == "message" else value.as_json())
            if normalise(got) != normalise(json.loads(rest)):
                fail("stream yields %s, expected %s" % (json.dumps(got), rest))
        elif key == "latch":
            words = rest.split()
            given = dict(zip(words[::2], words[1::2]))
            latch = wire.Latch(int(given["latency"]), int(given["extrapolation_ticks"]),
                               int(given["braking_ticks"]), f32(float(given["initial"])))
        elif key == "tick":
            t, _, value = rest.partition(" -> ")
            got = latch.tick(int(t))
            if got != f32(float(value)):
                fail("tick %s: %r, expected %s" % (t, got, value))
        elif key == "receive":
            left, _, want = rest.partition(" -> ")
            q, value = left.split()
            receipt = latch.receive(int(q), f32(float(value)))
            if receipt[0] == "latched":
                text = "latched due %d" % receipt[1]
            else:
                text = "%s due %d tick %d" % receipt
            if text != want:
                fail("receive %s: %s, expected %s" % (left, text, want))
        elif key == "counts":
            counts["latch"] += 1
            words = rest.split()
            want = {words[i]: int(words[i + 1]) for i in range(0, len(words), 2)}
            if latch.counts != want:
                fail("counts %r, expected %r" % (latch.counts, want))
        else:
            failures.append("line not understood: %r" % line)
    if header.get("protocol_version") != wire.PROTOCOL_VERSION:
        failures.append("protocol_version %r" % header.get("protocol_version"))
    if header.get("max_frame_len") != wire.MAX_FRAME_LEN:
        failures.append("max_frame_len %r" % header.get("max_frame_len"))
    if min(counts.values()) == 0:
        failures.append("a kind of vector is missing: %r" % counts)
    for f in failures:
        print("MISMATCH " + f)
    print("checked %(frames)d frames, %(can)d CAN frames, %(streams)d streams, "
          "%(latch)d latch scenarios" % counts + (": %d mismatches" % len(failures) if failures else ": all match"))
    return 1 if failures else 0


# --- serve -------------------------------------------------------------

DISABLED, ENABLED, QUICK_STOP, FAULT = "Disabled", "Enabled", "QuickStopActive", "Fault"


class Port:
    """One pty: the firmware holds the master, the host opens the slave."""

    def __init__(self):
        self.master, self.slave = os.openpty()
        tty.setraw(self.slave)
        tty.setraw(self.master)
        os.set_blocking(self.master, False)
        self.path = os.ttyname(self.slave)
        self.receiver = wire.Receiver()
        self.rejected = 0

    def messages(self):
        out = []
        while True:
            try:
                data = os.read(self.master, 4096)
            except BlockingIOError:
                break
            except OSError:
                break
            if not data:
                break
            for kind, value in self.receiver.feed(data):
                if kind == "message":
                    out.append(value)
                else:
                    self.rejected += 1
        return out

    def send(self, data):
        try:
            os.write(self.master, data)
        except (BlockingIOError, OSError):
            pass  # a UART does not wait for its listener


class Platform:
    """States, heartbeat, feedback and the latch of WIRE-FORMAT.md §4–5,
    on a first-order stage (time constant `tau`, 0 for an ideal one)."""

    def __init__(self, args):
        self.args = args
        self.state = ENABLED if args.enabled_at_start else DISABLED
        self.fault_code = 0
        self.position = [args.start_pitch, 0.0, 0.0]
        self.velocity = [0.0, 0.0, 0.0]
        self.command = list(self.position)
        self.latches = None
        self.tunnel = 0.0
        self.tunnel_pending = 0.0
        self.heartbeat = 0
        self.ramp = None  # a quick stop's velocities
        self.events = open(args.events, "a", buffering=1) if args.events else None
        self.q = 0

    def log(self, **event):
        """One JSON line per lifecycle command and fault: a test's record."""
        if self.events:
            self.events.write(json.dumps(dict(tick=self.q, **event)) + "\n")

    def new_latches(self):
        # The line for L ticks, then braked over a hundredth of the rate.
        L, B = self.args.latch, wire.platform_braking_ticks(self.args.rate)
        self.latches = [wire.Latch(L, L, B, f32(p)) for p in self.position]

    def take(self, message, reply):
        name = message if isinstance(message, str) else next(iter(message))
        body = message[name] if isinstance(message, dict) else None
        if name == "PlatformCommand":
            self.command_(body, reply)
        elif name == "PlatformSetpoint" and self.state == ENABLED:
            for axis, latch in enumerate(self.latches):
                latch.receive(body["sample_sequence"], body["position"][axis])
            self.tunnel = self.tunnel_pending
        elif name == "TunnelSetpoint" and self.state == ENABLED:
            self.tunnel_pending = body["speed_m_per_s"]

    def command_(self, command, reply):
        before = self.state
        self.apply_command(command, reply)
        self.log(command=command, state_before=before, state=self.state)

    def apply_command(self, command, reply):
        if command == "RequestIdentity":
            reply({"PlatformIdentity": {
                "serial_number": 0x0F1E, "firmware_version": [0, 1, 0],
                "protocol_version": wire.PROTOCOL_VERSION,
                "sample_rate_hz": self.args.rate, "latch_ticks": self.args.latch}})
        elif command == "Enable" and self.state in (DISABLED, QUICK_STOP):
            self.state, self.ramp = ENABLED, None
            self.new_latches()  # the setpoint in force: where the stages stand
        elif command == "Disable" and self.state in (ENABLED, QUICK_STOP):
            self.state, self.ramp = DISABLED, None
            self.command = list(self.position)
        elif command == "QuickStop" and self.state == ENABLED:
            self.state, self.ramp = QUICK_STOP, list(self.velocity)
            self.command = list(self.position)
        elif command == "FaultReset" and self.state == FAULT:
            self.state, self.fault_code = DISABLED, 0
            self.command = list(self.position)

    def fault(self, code):
        if self.state != FAULT:
            self.log(fault=code, state_before=self.state, state=FAULT)
            self.state, self.fault_code, self.ramp = FAULT, code, None
            self.command = list(self.position)

    def tick(self, q, dt):
        """Tick q (the conversion of sample q): the latch, then the stage."""
        self.q = q
        if self.state == ENABLED:
            self.command = [latch.tick(q) for latch in self.latches]
        elif self.state == QUICK_STOP:
            for axis in range(3):
                v = self.ramp[axis]
                slowed = v - math.copysign(min(abs(v), self.args.quick_stop_deceleration * dt), v)
                self.command[axis] += 0.5 * (v + slowed) * dt
                self.ramp[axis] = slowed
        tau = self.args.stage_tau
        for axis in range(3):
            before = self.position[axis]
            if tau <= 0:
                self.position[axis] = self.command[axis]
            else:
                self.position[axis] += (self.command[axis] - before) * (1 - math.exp(-dt / tau))
            self.velocity[axis] = (self.position[axis] - before) / dt

    def feedback(self, q):
        return {"PlatformFeedback": {
            "sequence": q % wire.U32, "device_time_us": q * 1_000_000 // self.args.rate,
            "position": list(self.position), "velocity": list(self.velocity),
            "following_error": [c - p for c, p in zip(self.command, self.position)]}}

    def beat(self):
        self.heartbeat = (self.heartbeat + 1) % wire.U32
        return {"PlatformHeartbeat": {"counter": self.heartbeat, "state": self.state,
                                      "fault_code": self.fault_code}}


class Balance:
    """A synthetic wrench: the payload's weight on Fz plus a wing-beat-like
    oscillation, small constants and noise on the rest, as counts."""

    FULL_SCALE = (1 << 23) - 1

    def __init__(self, args):
        self.args = args
        self.rate = args.rate
        self.random = random.Random(args.seed)
        self.counts_per_unit = [args.counts_per_n] * 3 + [args.counts_per_n_m] * 3

    def identity(self):
        return {"BalanceIdentity": {
            "serial_number": 0x0B1A, "firmware_version": [0, 1, 0],
            "protocol_version": wire.PROTOCOL_VERSION, "sample_rate_hz": self.rate,
            "counts_per_unit": self.counts_per_unit, "calibration": None}}

    def sample(self, q, t):
        a = self.args
        beat = math.sin(2 * math.pi * a.wingbeat_hz * t)
        wrench = [0.0, 0.0, a.mass_kg * 9.80665 + a.z_amplitude_n * beat,
                  0.0, 1e-5 * beat, 0.0]
        counts, status = [], 0
        for channel, w in enumerate(wrench):
            c = round(w * self.counts_per_unit[channel] + self.random.gauss(0, a.noise_counts))
            if abs(c) >= self.FULL_SCALE:
                status |= 1 << channel
                c = max(-self.FULL_SCALE, min(self.FULL_SCALE, c))
            counts.append(c)
        return {"BalanceSample": {"sequence": q % wire.U32, "device_time_us": int(t * 1e6),
                                  "counts": counts, "status": status}}


# How long a hold of this process must be before its sample clock slips
# rather than catching up, s: longer than the host's stream watchdog, so
# the host has stopped on the stall by then.
SLIP_AFTER_S = 1.0


def serve(args):
    balance_port, platform_port = Port(), Port()
    balance, platform = Balance(args), Platform(args)
    print("balance %s" % balance_port.path)
    print("platform %s" % platform_port.path, flush=True)
    faulted = []
    signal.signal(signal.SIGUSR1, lambda *_: faulted.append(True))
    streaming = args.autostart
    start = time.monotonic()
    q, next_due = 0, None
    heartbeat_every = max(1, args.rate // args.heartbeat_hz)
    feedback_every = max(1, args.rate // args.feedback_hz)
    dt = 1.0 / args.rate
    heartbeat_s = 1.0 / args.heartbeat_hz
    next_heartbeat = start
    while args.duration is None or time.monotonic() - start < args.duration:
        for m in balance_port.messages():
            command = m.get("BalanceCommand") if isinstance(m, dict) else None
            if command == "StartStream" and not streaming:
                streaming, next_due = True, time.monotonic()
            elif command == "StopStream":
                streaming = False
            elif command == "RequestIdentity":
                balance_port.send(wire.frame(balance.identity()))
            elif isinstance(command, dict) and "SetRate" in command:
                hz = command["SetRate"]["hz"]
                if 1 <= hz <= 20_000:
                    balance.rate = hz  # the identity tells the truth
        for m in platform_port.messages():
            platform.take(m, lambda reply: platform_port.send(wire.frame(reply)))
        due = args.fault_after is not None and time.monotonic() - start >= args.fault_after
        if (faulted or due) and "done" not in faulted:
            # Once: FaultReset then clears it, as the spec's table says.
            faulted.append("done")
            platform.fault(args.fault_code)
        now = time.monotonic()
        if not streaming:
            # No ticks: the latch waits; heartbeat and feedback on wall time.
            if now >= next_heartbeat:
                next_heartbeat = now + heartbeat_s
                platform_port.send(wire.frame(platform.beat()) + wire.frame(platform.feedback(q)))
            select.select([balance_port.master, platform_port.master], [], [], 0.002)
            continue
        out_balance, out_platform = bytearray(), bytearray()
        if now - next_due > SLIP_AFTER_S:
            # This process was held off the CPU for longer than any host
            # stall (a microcontroller is not held at all): the clock
            # slips. A shorter hold is made up in one burst, the ticks
            # kept on wall time, as a converter's are: a clock that slipped
            # at every hold of this machine ran 0.9 % slow, and the host,
            # placing ticks on the configured rate, rightly found every
            # setpoint late.
            next_due = now
        while next_due <= now:
            # One firmware for both: tick q is the conversion of sample q.
            platform.tick(q, dt)
            out_balance += wire.frame(balance.sample(q, q * dt))
            if q % feedback_every == 0:
                out_platform += wire.frame(platform.feedback(q))
            if q % heartbeat_every == 0:
                out_platform += wire.frame(platform.beat())
            q += 1
            next_due += 1.0 / balance.rate
        if out_balance:
            balance_port.send(bytes(out_balance))
        if out_platform:
            platform_port.send(bytes(out_platform))
        wait = next_due - time.monotonic()
        select.select([balance_port.master, platform_port.master], [], [], max(0.0, min(wait, 0.001)))
    return 0


def main():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = parser.add_subparsers(dest="mode", required=True)
    c = sub.add_parser("check", help="run every test vector")
    c.add_argument("vectors")
    s = sub.add_parser("serve", help="a balance and a platform on two ptys")
    s.add_argument("--rate", type=int, default=2000, help="balance sample rate, Hz")
    s.add_argument("--latch", type=int, default=20, help="the platform's latch L, ticks")
    s.add_argument("--duration", type=float, help="stop after this many seconds")
    s.add_argument("--autostart", action="store_true", help="stream without StartStream")
    s.add_argument("--enabled-at-start", action="store_true", help="the platform starts Enabled")
    s.add_argument("--start-pitch", type=float, default=0.0, help="the stage's pitch at power-up, rad")
    s.add_argument("--stage-tau", type=float, default=0.0, help="first-order stage time constant, s (0: ideal)")
    s.add_argument("--quick-stop-deceleration", type=float, default=50.0, help="per axis, rad/s^2 or m/s^2")
    s.add_argument("--fault-after", type=float, help="go to Fault this many seconds after start (or on SIGUSR1)")
    s.add_argument("--fault-code", type=lambda v: int(v, 0), default=0x5441)
    s.add_argument("--heartbeat-hz", type=int, default=100)
    s.add_argument("--feedback-hz", type=int, default=200)
    s.add_argument("--counts-per-n", type=float, default=2e7)
    s.add_argument("--counts-per-n-m", type=float, default=1e9)
    s.add_argument("--mass-kg", type=float, default=2.032e-3, help="the payload whose weight Fz reads")
    s.add_argument("--z-amplitude-n", type=float, default=0.015, help="the wing beat's Z amplitude, N")
    s.add_argument("--wingbeat-hz", type=float, default=20.0)
    s.add_argument("--noise-counts", type=float, default=20.0)
    s.add_argument("--seed", type=int, default=1)
    s.add_argument("--events", help="append each lifecycle command and fault as a JSON line here")
    args = parser.parse_args()
    if args.mode == "check":
        return check(args.vectors)
    return serve(args)


if __name__ == "__main__":
    sys.exit(main())
