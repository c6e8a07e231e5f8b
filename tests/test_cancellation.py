"""Device run loops stop when cancelled, even when a library swallowed the CancelledError
(asyncio.wait_for in Python 3.11 can, when its awaitable completes as the cancel arrives)."""

from __future__ import annotations

import asyncio

import pytest

from drivers.ble.metawear import create_imu
from pointd.runtime.devices import honour_cancellation
from tests.peers.ble_link import RecordingSink


async def test_honour_cancellation_is_a_no_op_until_a_cancel_is_requested():
    rounds = 0

    async def loop() -> None:
        nonlocal rounds
        while True:
            honour_cancellation()
            rounds += 1
            try:
                await asyncio.sleep(10)
            except asyncio.CancelledError:
                pass  # what a buggy library does: the request is lost, the task runs on

    task = asyncio.get_running_loop().create_task(loop())
    await asyncio.sleep(0.05)
    assert rounds == 1 and not task.done()
    task.cancel()
    with pytest.raises(asyncio.CancelledError):
        await asyncio.wait_for(task, 2.0)
    assert rounds == 1  # stopped at the next round instead of sleeping again


async def test_ble_driver_stops_when_its_connect_swallows_the_cancel():
    imu = create_imu(
        {"kind": "metawear", "name": "bob", "address": "AA:BB:CC:DD:EE:FF", "reconnect_max_s": 0.05}
    )
    attempts = 0

    async def swallowing_connect():
        nonlocal attempts
        attempts += 1
        try:
            await asyncio.sleep(10)
        except asyncio.CancelledError:
            raise OSError("connect aborted") from None  # the cancel turned into an error
        raise AssertionError("not reached")

    imu._connect_once = swallowing_connect
    sink = RecordingSink()
    task = asyncio.get_running_loop().create_task(imu.run(sink))
    await asyncio.sleep(0.05)
    task.cancel()
    with pytest.raises(asyncio.CancelledError):
        await asyncio.wait_for(task, 2.0)
    assert attempts == 1
    assert str(sink.links[-1].state) == "disconnected"
