"""Fuzz the MetaWear and Myo notification decoders (issue 6, "Bad input").

Each decoder gets 10,000 generated notifications (seeded mutations of valid
packets mixed with random bytes, see `benchmarks.fuzz.Mutator`) plus a
hypothesis run (1,000 derandomized examples) over arbitrary bytes. `feed` must never raise, every packet is
either delivered (sample / button) or counted as dropped, delivered values stay
in the documented ranges, and a valid packet after garbage still decodes.
"""

from __future__ import annotations

import asyncio
import math
import struct
from collections.abc import Callable

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from benchmarks.fuzz import Mutator
from drivers.ble.metawear import READ_BATTERY, MetaWearDecoder
from drivers.ble.myo import ACCEL_SCALE, GYRO_SCALE, ORIENTATION_SCALE, MyoDecoder
from pointd.core.types import ButtonEvent, Sample

N_INPUTS = 10_000
#: Hypothesis examples per property (the seeded loops above carry the 10,000-input budget).
N_EXAMPLES = 1_000
#: Every this many fuzz inputs a known-good packet checks the decoder still works.
PROBE_EVERY = 50

pytestmark = pytest.mark.timeout(60)

BATTERY_HEAD = READ_BATTERY[:2]  # the reply to a battery read starts like the request


def metawear_quaternion(q: tuple[float, float, float, float]) -> bytes:
    """A sensor-fusion quaternion notification (module 0x19, register 0x07)."""
    return b"\x19\x07" + struct.pack("<4f", *q)


def myo_imu(q: tuple[float, ...], accel: tuple[float, ...], gyro_dps: tuple[float, ...]) -> bytes:
    """A 20-byte Myo IMU notification in the firmware's fixed-point scales."""
    raw = [round(c * ORIENTATION_SCALE) for c in q]
    raw += [round(c * ACCEL_SCALE) for c in accel]
    raw += [round(c * GYRO_SCALE) for c in gyro_dps]
    return struct.pack("<10h", *raw)


class Collector:
    """Records what a decoder delivers."""

    def __init__(self) -> None:
        self.samples: list[Sample] = []
        self.buttons: list[ButtonEvent] = []

    @property
    def delivered(self) -> int:
        return len(self.samples) + len(self.buttons)


def _metawear() -> tuple[MetaWearDecoder, Collector]:
    dec, out = MetaWearDecoder(), Collector()
    dec.on_sample = out.samples.append
    dec.on_button = out.buttons.append
    return dec, out


def _myo() -> tuple[MyoDecoder, Collector]:
    dec, out = MyoDecoder(), Collector()
    dec.on_sample = out.samples.append
    return dec, out


METAWEAR_SEEDS = [
    metawear_quaternion((1.0, 0.0, 0.0, 0.0)),
    metawear_quaternion((0.7071, 0.0, 0.7071, 0.0)),
    metawear_quaternion((0.5, -0.5, 0.5, -0.5)),
    b"\x01\x01\x01",
    b"\x01\x01\x00",
    bytes.fromhex("118c0063"),  # a battery reply (a waiter takes it, else it is malformed)
]
MYO_SEEDS = [
    myo_imu((1.0, 0.0, 0.0, 0.0), (0.0, 0.0, 1.0), (0.0, 0.0, 0.0)),
    myo_imu((0.5, 0.5, -0.5, 0.5), (0.1, -0.2, 0.98), (10.0, -250.0, 3.0)),
]
METAWEAR_PROBE = metawear_quaternion((0.6, 0.0, 0.8, 0.0))
MYO_PROBE = myo_imu((0.0, 0.6, 0.0, 0.8), (0.5, 0.25, -1.0), (90.0, 0.0, -45.0))


def check_sample(s: Sample, t: float, max_component: float) -> None:
    """A delivered sample: right timestamp, finite values in the documented ranges."""
    assert s.t == t
    assert all(math.isfinite(c) and abs(c) <= max_component for c in s.q), s
    for vec in (s.accel, s.gyro):
        assert vec is None or all(math.isfinite(c) for c in vec), s


def _fuzz(
    make: Callable[[], tuple[MetaWearDecoder | MyoDecoder, Collector]],
    seeds: list[bytes],
    probe: bytes,
    check_probe: Callable[[Sample], None],
    max_component: float,
    n: int,
    seed: int,
) -> dict:
    dec, out = make()
    gen = Mutator(seeds, seed=seed)
    fed = 0
    loop = asyncio.new_event_loop()  # only to make futures: a reply waiter as the driver has
    waiters: list[asyncio.Future] = []
    for i in range(n):
        pending = getattr(dec, "pending", None)
        if pending is not None and BATTERY_HEAD not in pending and i % 100 == 0:
            waiters.append(loop.create_future())
            pending[BATTERY_HEAD] = waiters[-1]
        data = gen.generate()
        before = (dec.received, dec.dropped_malformed, out.delivered)
        t = float(i)
        dec.feed(data, t)  # must not raise
        fed += 1
        assert dec.received == before[0] + 1
        dropped = dec.dropped_malformed - before[1]
        delivered = out.delivered - before[2]
        # a reply to a waiter is neither; otherwise exactly one outcome
        assert dropped + delivered <= 1, (data.hex(), dropped, delivered)
        if delivered and out.samples and out.samples[-1].t == t:
            check_sample(out.samples[-1], t, max_component)
        if i % PROBE_EVERY == PROBE_EVERY - 1:
            n_samples = len(out.samples)
            dec.feed(probe, t + 0.5)
            fed += 1
            assert len(out.samples) == n_samples + 1, "a valid packet after garbage was lost"
            check_probe(out.samples[-1])
    assert dec.received == fed
    replies = [w.result() for w in waiters if w.done()]
    loop.close()
    assert all(r[:2] == BATTERY_HEAD for r in replies)
    silent = dec.received - dec.dropped_malformed - out.delivered
    assert silent == len(replies), "a packet was neither delivered, dropped nor a reply"
    return {
        "replies": len(replies),
        "fed": fed,
        "dropped": dec.dropped_malformed,
        "samples": len(out.samples),
        "buttons": len(out.buttons),
        "silent": silent,
    }


def _probe_metawear(s: Sample) -> None:
    assert s.q == pytest.approx((0.6, 0.0, 0.8, 0.0), abs=1e-6)


def _probe_myo(s: Sample) -> None:
    assert s.q == pytest.approx((0.0, 0.6, 0.0, 0.8), abs=1e-4)
    assert s.accel == pytest.approx((0.5, 0.25, -1.0), abs=1e-3)
    assert s.gyro == pytest.approx(tuple(math.radians(v) for v in (90.0, 0.0, -45.0)), abs=1e-3)


def fuzz_metawear(n: int, seed: int) -> dict:
    """Feed `n` generated notifications to a MetaWearDecoder; assert its invariants."""
    return _fuzz(_metawear, METAWEAR_SEEDS, METAWEAR_PROBE, _probe_metawear, 1.01, n, seed)


def fuzz_myo(n: int, seed: int) -> dict:
    """Feed `n` generated notifications to a MyoDecoder; assert its invariants."""
    return _fuzz(_myo, MYO_SEEDS, MYO_PROBE, _probe_myo, 2.0, n, seed)


def metawear_target() -> Callable[[bytes], None]:
    """A one-input callable for atheris: feed, never raise, counters add up."""
    dec, out = _metawear()

    def target(data: bytes) -> None:
        dec.feed(data, 0.0)
        assert dec.received >= dec.dropped_malformed + out.delivered

    return target


def myo_target() -> Callable[[bytes], None]:
    """A one-input callable for atheris (see `metawear_target`)."""
    dec, out = _myo()

    def target(data: bytes) -> None:
        dec.feed(data, 0.0)
        assert dec.received == dec.dropped_malformed + out.delivered

    return target


# -- tests ----------------------------------------------------------------------------------


def test_metawear_fuzz_counts_add_up():
    counts = fuzz_metawear(N_INPUTS, seed=6)
    assert counts["fed"] >= N_INPUTS
    # the mix must exercise every outcome, or the fuzzer proves nothing
    assert counts["dropped"] > 1000 and counts["samples"] > 500 and counts["buttons"] > 10
    # replies to a waiting read are the only packets that are neither delivered nor dropped
    assert counts["silent"] == counts["replies"] > 10


def test_myo_fuzz_counts_add_up():
    counts = fuzz_myo(N_INPUTS, seed=6)
    assert counts["fed"] >= N_INPUTS
    assert counts["dropped"] > 1000 and counts["samples"] > 500
    assert counts["silent"] == 0  # the Myo decoder has no silent path


@settings(
    max_examples=N_EXAMPLES,
    derandomize=True,
    deadline=None,
    suppress_health_check=[HealthCheck.too_slow],
    database=None,
)
@given(data=st.binary(max_size=40))
def test_metawear_any_bytes(data):
    dec, out = _metawear()
    dec.feed(data, 1.0)
    assert dec.received == 1
    assert dec.dropped_malformed + out.delivered <= 1
    for s in out.samples:
        check_sample(s, 1.0, 1.01)
    dec.feed(METAWEAR_PROBE, 2.0)
    _probe_metawear(out.samples[-1])


@settings(max_examples=N_EXAMPLES, derandomize=True, deadline=None, database=None)
@given(data=st.binary(min_size=18, max_size=22))
def test_myo_near_valid_lengths(data):
    dec, out = _myo()
    dec.feed(data, 1.0)
    assert dec.dropped_malformed + out.delivered == 1
    if out.samples:
        s = out.samples[0]
        check_sample(s, 1.0, 2.0)
        assert 0.9 < math.sqrt(sum(c * c for c in s.q)) < 1.1


def test_metawear_rejects_non_finite_quaternions():
    dec, out = _metawear()
    for bad in (float("nan"), float("inf"), -float("inf"), 1.5):
        dec.feed(metawear_quaternion((bad, 0.0, 0.0, 0.0)), 0.0)
    assert out.samples == [] and dec.dropped_malformed == 4
