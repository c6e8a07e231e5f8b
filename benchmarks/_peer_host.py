"""N protocol peers of one kind in one process, for the driver scale benchmark.

    python -m benchmarks._peer_host KIND N

KIND is crazyflie (tests/peers/crazyflie_peer.FakeCrazyflie, CRTP over cflib's UDP
transport), mavlink (tests/peers/mavlink_vehicle.MavlinkVehicle, ArduPilot copter, MAVLink 2
over UDP), bebop (tests/peers/bebop_peer.FakeBebop, ARSDK3 over UDP) or metawear
(tests/peers/metawear_peer.MetaWearPeer behind bumble's TCP virtual controllers: the line
printed has the central's transport spec and each board's address). Prints one JSON line with
what the drivers connect to, serves until stdin closes, then prints one JSON line with its CPU
seconds. The peers run in a process of their own so the driver process's CPU is the drivers'.
"""

from __future__ import annotations

import asyncio
import json
import sys
import time

from benchmarks._priority import as_hardware


def _threads(kind: str, n: int) -> None:
    if kind == "crazyflie":
        from tests.peers.crazyflie_peer import FakeCrazyflie

        peers = [FakeCrazyflie().start() for _ in range(n)]
        uris = [f"udp://127.0.0.1:{p.port}" for p in peers]
    else:
        from tests.peers.mavlink_vehicle import MavlinkVehicle

        peers = [MavlinkVehicle("ardupilot", gcs_timeout=30.0).start() for _ in range(n)]
        uris = [f"udpout:127.0.0.1:{p.port}" for p in peers]
    print(json.dumps({"uris": uris}), flush=True)
    sys.stdin.read()
    for p in peers:
        p.stop()


async def _bebops(n: int) -> None:
    from tests.peers.bebop_peer import FakeBebop

    peers = [FakeBebop(discovery_port=0) for _ in range(n)]
    for p in peers:
        await p.start()
    print(json.dumps({"uris": [f"127.0.0.1:{p.discovery_port}" for p in peers]}), flush=True)
    await asyncio.get_running_loop().run_in_executor(None, sys.stdin.read)
    for p in peers:
        await p.stop()


async def _metawears(n: int) -> None:
    """N boards on one bumble LocalLink, the central's controller on a TCP server.

    (bumble.apps.controllers takes exactly two transports, whatever its usage line says, so
    the controllers are made here: one for the central, reached over TCP, and one per board
    on the same link, in-process.)"""
    from bumble.controller import Controller
    from bumble.link import LocalLink
    from bumble.transport import open_transport

    from tests.peers.ble_link import free_port
    from tests.peers.metawear_peer import MetaWearPeer

    link = LocalLink()
    port = free_port()
    central = await open_transport(f"tcp-server:127.0.0.1:{port}")
    Controller("central", host_source=central.source, host_sink=central.sink, link=link)
    addresses = [f"F1:BE:00:00:{i // 256:02X}:{i % 256 + 1:02X}" for i in range(n)]
    peers = [MetaWearPeer(link, model="MetaMotionS", address=a) for a in addresses]
    for peer in peers:
        await peer.start()
    print(json.dumps({"transport": f"tcp-client:127.0.0.1:{port}", "addresses": addresses}),
          flush=True)  # fmt: skip
    await asyncio.get_running_loop().run_in_executor(None, sys.stdin.read)
    for peer in peers:
        await peer.stop()
    await central.close()


def main() -> None:
    kind, n = sys.argv[1], int(sys.argv[2])
    as_hardware()  # the peers stand for devices, which do not share the drivers' CPU
    c0 = time.process_time()
    if kind in ("crazyflie", "mavlink"):
        _threads(kind, n)
    elif kind == "bebop":
        asyncio.run(_bebops(n))
    elif kind == "metawear":
        asyncio.run(_metawears(n))
    else:
        raise SystemExit(f"unknown kind {kind!r}")
    print(json.dumps({"cpu_s": time.process_time() - c0}), flush=True)


if __name__ == "__main__":
    main()
