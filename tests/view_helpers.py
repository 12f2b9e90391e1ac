"""Shared by the view tests: one short simulated dive replayed once per test process into a
view that serves it (a plain WebSocket client subscribed to every channel keeps the first
message of each) and records it to MCAP."""

from __future__ import annotations

import asyncio
import base64
import json
import socket
import struct
import threading
from dataclasses import dataclass
from pathlib import Path
from typing import Any

#: Seconds of simulated dive: long enough for keyframes, a map and every image stream.
DIVE_S = 2.4
SUBPROTOCOL = "foxglove.sdk.v1"  # what foxglove-sdk 0.30's server speaks
MESSAGE_DATA = 0x01  # server binary opcode: subscription id u32, log time u64, payload
_cache: dict[str, Any] = {}


@dataclass
class Replayed:
    bag: Path
    mcap: Path
    first: dict  # topic -> (schema name, schema bytes, payload), as the client received it
    advertised: dict  # topic -> the channel's advertisement
    pipeline: Any
    stats: dict


def free_port() -> int:
    """A port nobody listens on at this moment (127.0.0.1)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def short_dive(tmp_path_factory) -> Path:
    if "bag" not in _cache:
        from mapper.sim.dive import simulate_dive
        from mapper.sim.record import write_dive

        bag = tmp_path_factory.mktemp("view_dive") / "pier.bag"
        write_dive(simulate_dive("pier", duration_s=DIVE_S, seed=3), bag)
        _cache["bag"] = bag
    return _cache["bag"]


async def _collect(port: int, n_topics: int, start, timeout: float = 90.0):
    """The user's check of the protocol: subscribe to every advertised channel, start the
    replay, keep the first message on each."""
    import websockets

    uri = f"ws://127.0.0.1:{port}"
    async with websockets.connect(uri, subprotocols=[SUBPROTOCOL], max_size=None) as ws:
        assert ws.subprotocol == SUBPROTOCOL
        assert json.loads(await ws.recv())["op"] == "serverInfo"
        channels: dict[int, dict] = {}
        while len(channels) < n_topics:
            m = json.loads(await asyncio.wait_for(ws.recv(), 10))
            if m["op"] == "advertise":
                channels.update({c["id"]: c for c in m["channels"]})
        subs = [{"id": i, "channelId": cid} for i, cid in enumerate(channels)]
        await ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))
        by_sub = {s["id"]: channels[s["channelId"]] for s in subs}
        start()
        first: dict[str, tuple] = {}
        loop = asyncio.get_running_loop()
        deadline = loop.time() + timeout
        while len(first) < len(by_sub) and loop.time() < deadline:
            m = await asyncio.wait_for(ws.recv(), max(0.1, deadline - loop.time()))
            if isinstance(m, str) or m[0] != MESSAGE_DATA:
                continue
            sub, _log_time = struct.unpack_from("<IQ", m, 1)
            ch = by_sub[sub]
            if ch["topic"] not in first:
                first[ch["topic"]] = (ch["schemaName"], base64.b64decode(ch["schema"]), m[13:])
        return first, {c["topic"]: c for c in channels.values()}


def replayed(tmp_path_factory) -> Replayed:
    """The short dive through ``replay_into`` with a server and an MCAP file (once)."""
    if "replayed" in _cache:
        return _cache["replayed"]
    from mapper.rig import load_rig
    from mapper.view import ViewConfig, open_view
    from mapper.view.channels import topics
    from mapper.view.replay import replay_into

    bag = short_dive(tmp_path_factory)
    mcap = tmp_path_factory.mktemp("view_mcap") / "view.mcap"
    port = free_port()
    # every stream as often as it likes, so that a short dive gives each several messages
    fast = ViewConfig(frame_hz=50, image_hz=50, map_hz=50, trajectory_hz=50, cells="known")
    view = open_view(load_rig(None), f"127.0.0.1:{port}", mcap, fast)
    out: dict = {}

    def replay() -> None:
        out["pipeline"] = replay_into(view, bag, speed=0)

    thread = threading.Thread(target=replay, daemon=True)
    try:
        first, advertised = asyncio.run(_collect(port, len(topics()), thread.start))
    finally:
        thread.join(120)
        view.close()
    _cache["replayed"] = Replayed(bag, mcap, first, advertised, out["pipeline"], view.stats())
    return _cache["replayed"]
