"""The tether wire protocol v2, written from firmware-proto/WIRE-FORMAT.md
alone: COBS, CRC-32C, postcard for the message table, the stream
receiver's outcomes, and the platform's setpoint latch. Standard library
only, so that nothing of the Rust side (nor a shared package) is in it.
"""

import struct

PROTOCOL_VERSION = 3
MAX_FRAME_LEN = 247
LATCH_CAPACITY = 1024
U32 = 1 << 32


def f32(x):
    """Rounds a Python float to the nearest f32, as a Python float."""
    return struct.unpack("<f", struct.pack("<f", x))[0]


# --- CRC-32C (Castagnoli), reflected 0x82F63B78, init/xorout 0xFFFFFFFF ---
_CRC_TABLE = []
for _n in range(256):
    _c = _n
    for _ in range(8):
        _c = (_c >> 1) ^ 0x82F63B78 if _c & 1 else _c >> 1
    _CRC_TABLE.append(_c)


def crc32c(data):
    crc = 0xFFFFFFFF
    for b in data:
        crc = _CRC_TABLE[(crc ^ b) & 0xFF] ^ (crc >> 8)
    return crc ^ 0xFFFFFFFF


assert crc32c(b"123456789") == 0xE3069283


# --- COBS ---
def cobs_encode(data):
    out = bytearray([0])
    code_at, code = 0, 1
    for b in data:
        if b == 0:
            out[code_at] = code
            code_at, code = len(out), 1
            out.append(0)
        else:
            out.append(b)
            code += 1
            if code == 0xFF:
                out[code_at] = code
                code_at, code = len(out), 1
                out.append(0)
    out[code_at] = code
    return bytes(out)


class CobsError(Exception):
    pass


def cobs_decode(data):
    out = bytearray()
    i = 0
    while i < len(data):
        code = data[i]
        if code == 0 or (i + code > len(data) and code != 1):
            raise CobsError()
        out += data[i + 1 : i + code]
        i += code
        if code != 0xFF and i < len(data):
            out.append(0)
    return bytes(out)


# --- postcard ---
def put_varint(value, out):
    while True:
        byte = value & 0x7F
        value >>= 7
        if value:
            out.append(byte | 0x80)
        else:
            out.append(byte)
            return


class PayloadError(Exception):
    pass


class Reader:
    def __init__(self, data):
        self.data, self.at = data, 0

    def byte(self):
        if self.at >= len(self.data):
            raise PayloadError("message cut short")
        b = self.data[self.at]
        self.at += 1
        return b

    def varint(self, bits):
        value, shift = 0, 0
        while True:
            b = self.byte()
            value |= (b & 0x7F) << shift
            shift += 7
            if not b & 0x80:
                break
            if shift > bits + 7:
                raise PayloadError("varint too long")
        if value >= 1 << bits:
            raise PayloadError("varint out of range")
        return value

    def take(self, n):
        if self.at + n > len(self.data):
            raise PayloadError("message cut short")
        chunk = self.data[self.at : self.at + n]
        self.at += n
        return chunk


# Types: "u8" "u16" "u32" "u64" "i32" "f32", ("array", T, n), ("option", T),
# ("struct", [(name, T)]), ("enum", [(name, None | T)]).
def struct_of(*fields):
    return ("struct", list(fields))


def array(t, n):
    return ("array", t, n)


F3 = array("f32", 3)
DRIVE_STATE = ("enum", [("Disabled", None), ("Enabled", None), ("QuickStopActive", None), ("Fault", None)])
MESSAGE = (
    "enum",
    [
        ("BalanceSample", struct_of(("sequence", "u32"), ("device_time_us", "u64"), ("counts", array("i32", 6)), ("status", "u8"))),
        (
            "BalanceIdentity",
            struct_of(
                ("serial_number", "u32"),
                ("firmware_version", array("u8", 3)),
                ("protocol_version", "u8"),
                ("sample_rate_hz", "u32"),
                ("counts_per_unit", array("f32", 6)),
                ("calibration", ("option", array(array("f32", 6), 6))),
            ),
        ),
        (
            "BalanceCommand",
            ("enum", [("StartStream", None), ("StopStream", None), ("SetRate", struct_of(("hz", "u32"))), ("RequestIdentity", None)]),
        ),
        ("PlatformSetpoint", struct_of(("sample_sequence", "u32"), ("position", F3))),
        (
            "PlatformFeedback",
            struct_of(("sequence", "u32"), ("device_time_us", "u64"), ("position", F3), ("velocity", F3), ("following_error", F3)),
        ),
        (
            "PlatformCommand",
            ("enum", [("Enable", None), ("Disable", None), ("QuickStop", None), ("FaultReset", None), ("RequestIdentity", None)]),
        ),
        ("PlatformHeartbeat", struct_of(("counter", "u32"), ("state", DRIVE_STATE), ("fault_code", "u16"))),
        ("TunnelSetpoint", struct_of(("speed_m_per_s", "f32"))),
        ("TunnelFeedback", struct_of(("device_time_us", "u64"), ("measured_speed_m_per_s", "f32"))),
        (
            "PlatformIdentity",
            struct_of(
                ("serial_number", "u32"),
                ("firmware_version", array("u8", 3)),
                ("protocol_version", "u8"),
                ("sample_rate_hz", "u32"),
                ("latch_ticks", "u32"),
            ),
        ),
    ],
)
MESSAGE_INDEX = {name: i for i, (name, _) in enumerate(MESSAGE[1])}
_BITS = {"u16": 16, "u32": 32, "u64": 64}


def encode_value(t, value, out):
    if t == "u8":
        out.append(value)
    elif isinstance(t, str) and t in _BITS:
        put_varint(value, out)
    elif t == "i32":
        put_varint(((value << 1) ^ (value >> 31)) & 0xFFFFFFFF, out)
    elif t == "f32":
        out += struct.pack("<f", value)
    elif t[0] == "array":
        assert len(value) == t[2]
        for v in value:
            encode_value(t[1], v, out)
    elif t[0] == "option":
        if value is None:
            out.append(0)
        else:
            out.append(1)
            encode_value(t[1], value, out)
    elif t[0] == "struct":
        for name, ft in t[1]:
            encode_value(ft, value[name], out)
    elif t[0] == "enum":
        name, inner = (value, None) if isinstance(value, str) else next(iter(value.items()))
        index = [n for n, _ in t[1]].index(name)
        put_varint(index, out)
        if t[1][index][1] is not None:
            encode_value(t[1][index][1], inner, out)
    else:
        raise ValueError(t)


def decode_value(t, r):
    if t == "u8":
        return r.byte()
    if isinstance(t, str) and t in _BITS:
        return r.varint(_BITS[t])
    if t == "i32":
        z = r.varint(32)
        return (z >> 1) ^ -(z & 1)
    if t == "f32":
        return struct.unpack("<f", r.take(4))[0]
    if t[0] == "array":
        return [decode_value(t[1], r) for _ in range(t[2])]
    if t[0] == "option":
        tag = r.byte()
        if tag > 1:
            raise PayloadError("bad option tag")
        return decode_value(t[1], r) if tag else None
    if t[0] == "struct":
        return {name: decode_value(ft, r) for name, ft in t[1]}
    if t[0] == "enum":
        index = r.varint(32)
        if index >= len(t[1]):
            raise PayloadError("unknown variant %d" % index)
        name, inner = t[1][index]
        return name if inner is None else {name: decode_value(inner, r)}
    raise ValueError(t)


def encode_message(message):
    out = bytearray()
    encode_value(MESSAGE, message, out)
    return bytes(out)


def decode_message(payload):
    """The whole payload must be one message."""
    r = Reader(payload)
    message = decode_value(MESSAGE, r)
    if r.at != len(payload):
        raise PayloadError("bytes after the message")
    return message


def frame(message):
    raw = bytes([PROTOCOL_VERSION]) + encode_message(message)
    raw += struct.pack("<I", crc32c(raw))
    return cobs_encode(raw) + b"\x00"


class FrameError(Exception):
    def __init__(self, kind, found=None):
        super().__init__(kind)
        self.kind, self.found = kind, found

    def as_json(self):
        d = {"error": self.kind}
        if self.found is not None:
            d["found"] = self.found
        return d


def decode_body(body):
    """One frame's bytes without the delimiter: the message, or FrameError."""
    try:
        raw = cobs_decode(body)
    except CobsError:
        raise FrameError("Cobs")
    if len(raw) < 5:
        raise FrameError("TooShort")
    if crc32c(raw[:-4]) != struct.unpack("<I", raw[-4:])[0]:
        raise FrameError("Crc")
    if raw[0] != PROTOCOL_VERSION:
        raise FrameError("Version", raw[0])
    try:
        return decode_message(raw[1:-4])
    except PayloadError:
        raise FrameError("Payload")


class Receiver:
    """The stream receiver of WIRE-FORMAT.md §2: feed bytes, get outcomes."""

    def __init__(self):
        self.buffer = bytearray()
        self.overflowed = False

    def feed(self, data):
        """Yields ("message", m) or ("error", FrameError) per frame ended."""
        for b in data:
            if b != 0:
                if len(self.buffer) < MAX_FRAME_LEN - 1:
                    self.buffer.append(b)
                else:
                    self.overflowed = True
                continue
            if not self.buffer and not self.overflowed:
                continue
            if self.overflowed:
                outcome = ("error", FrameError("Oversize"))
            else:
                try:
                    outcome = ("message", decode_body(bytes(self.buffer)))
                except FrameError as e:
                    outcome = ("error", e)
            self.buffer.clear()
            self.overflowed = False
            yield outcome


# --- CAN FD forms ---
FD_LENGTHS = [0, 1, 2, 3, 4, 5, 6, 7, 8, 12, 16, 20, 24, 32, 48, 64]


def fd_length(n):
    return next(length for length in FD_LENGTHS if length >= n)


def i24(value):
    if not -(1 << 23) <= value < (1 << 23):
        raise ValueError("count beyond 24 bits")
    return (value & 0xFFFFFF).to_bytes(3, "little")


def can_fd_sample(sample):
    out = struct.pack("<IB", sample["sequence"], sample["status"])
    for c in sample["counts"]:
        out += i24(c)
    return out + b"\x00"


def can_classic_sample(sample):
    seq = sample["sequence"]
    payload = struct.pack("<HB", (seq >> 8) & 0xFFFF, sample["status"])
    for c in sample["counts"]:
        payload += i24(c)
    return [bytes([seq & 0xFF]) + payload[7 * p : 7 * p + 7] for p in range(3)]


CAN_ID = {
    "PlatformCommand": 0x010,
    "PlatformSetpoint": 0x020,
    "TunnelSetpoint": 0x030,
    "BalanceCommand": 0x120,
    "BalanceIdentity": 0x121,
    "PlatformFeedback": 0x200,
    "PlatformHeartbeat": 0x210,
    "PlatformIdentity": 0x220,
    "TunnelFeedback": 0x310,
}


def can_fd_message(message):
    name = message if isinstance(message, str) else next(iter(message))
    payload = encode_message(message)
    if len(payload) > 64:
        return None
    return CAN_ID[name], payload + bytes(fd_length(len(payload)) - len(payload))


# --- The latch (WIRE-FORMAT.md §5), one axis of f32 ---
def after(x, y):
    """x is after y, modulo 2^32."""
    return 1 <= (x - y) % U32 < 1 << 31


def platform_braking_ticks(rate_hz):
    """B: a hundredth of the sample rate, to the nearest tick (10 ms)."""
    return (rate_hz + 50) // 100


class Latch:
    def __init__(self, latency, extrapolation_ticks, braking_ticks, initial):
        self.latency = latency
        self.extrapolation = extrapolation_ticks
        self.braking = braking_ticks
        self.slots = {}
        self.tick_seen = None
        self.in_force = initial
        self.last = None  # (tick, value)
        self.previous = None
        self.counts = dict(latched=0, late=0, too_early=0, extrapolated=0, braked=0, held=0)

    def receive(self, q, value):
        due = (q + self.latency) % U32
        if self.tick_seen is not None:
            ahead = (due - self.tick_seen) % U32
            if ahead == 0 or ahead >= 1 << 31:
                self.counts["late"] += 1
                return ("late", due, self.tick_seen)
            if ahead >= LATCH_CAPACITY:
                self.counts["too_early"] += 1
                return ("too_early", due, self.tick_seen)
        self.slots[q % LATCH_CAPACITY] = (q, value)
        self.counts["latched"] += 1
        return ("latched", due)

    def tick(self, t):
        if self.tick_seen is None:
            ticks = [t]
        elif not after(t, self.tick_seen):
            return self.in_force
        else:
            n = (t - self.tick_seen) % U32
            ticks = [(self.tick_seen + i) % U32 for i in range(1, n + 1)]
        for tick in ticks:
            self._evaluate(tick)
        return self.in_force

    def _evaluate(self, tick):
        self.tick_seen = tick
        source = (tick - self.latency) % U32
        slot = self.slots.get(source % LATCH_CAPACITY)
        if slot is not None and slot[0] == source:
            del self.slots[source % LATCH_CAPACITY]
            self.in_force = slot[1]
            self.previous, self.last = self.last, (tick, slot[1])
            return
        if self.previous is None or self.last is None:
            self.counts["held"] += 1
            return
        (t1, a), (t2, b) = self.previous, self.last
        since = (tick - t2) % U32
        apart = max((t2 - t1) % U32, 1)
        L, B = self.extrapolation, self.braking
        if since <= L:
            self.counts["extrapolated"] += 1
            numerator, denominator = since, apart
        else:
            # Braked: after k of the B ticks the line has gone
            # L + k - k(k+1)/(2(B+1)) ticks' worth; then it rests.
            k = min(since - L, B)
            self.counts["braked" if since - L <= B else "held"] += 1
            numerator = 2 * (B + 1) * (L + k) - k * (k + 1)
            denominator = 2 * (B + 1) * apart
        fraction = f32(f32(numerator) / f32(denominator))
        self.in_force = f32(b + f32(f32(b - a) * fraction))
