"""A Foxglove WebSocket protocol client for the tests, framed by hand over the ``websockets``
library.

Independent of the SDK that serves the protocol: text frames are JSON operations
(``serverInfo``, ``advertise``, ``advertiseServices``, ``subscribe``, ``serviceCallFailure``),
binary frames start with an opcode byte (1: message data ``<u32 subscription, u64 log
time, payload>``; 2 and 3: service call request and response ``<u32 service, u32 call,
u32 encoding length, encoding, payload>``).
"""

from __future__ import annotations

import asyncio
import json
import socket
import struct
from dataclasses import dataclass, field
from typing import Any

import websockets

#: the subprotocols offered: the protocol's original name and the one the Foxglove SDK's
#: server speaks
SUBPROTOCOLS = ["foxglove.websocket.v1", "foxglove.sdk.v1"]


@dataclass
class Received:
    """A message data frame: topic, log time (ns) and payload bytes."""

    topic: str
    log_time: int
    data: bytes


@dataclass
class FoxgloveClient:
    """One connection: the server's info, its channels and services, and the frames received."""

    ws: Any
    info: dict[str, Any]
    channels: dict[str, dict[str, Any]] = field(default_factory=dict)
    services: dict[str, dict[str, Any]] = field(default_factory=dict)
    subscriptions: dict[int, str] = field(default_factory=dict)
    messages: list[Received] = field(default_factory=list)
    texts: list[dict[str, Any]] = field(default_factory=list)

    @classmethod
    async def connect(
        cls, url: str, rcvbuf: int | None = None, max_queue: int = 16
    ) -> FoxgloveClient:
        """Connect and read the server's greeting (its info, channels and services)."""
        sock = None
        if rcvbuf is not None:
            host, port = url.removeprefix("ws://").rsplit(":", 1)
            sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, rcvbuf)
            sock.connect((host, int(port)))
        ws = await websockets.connect(
            url,
            subprotocols=SUBPROTOCOLS,
            sock=sock,
            max_queue=max_queue,
            compression=None,
            open_timeout=10,
        )
        info = json.loads(await asyncio.wait_for(ws.recv(), 10))
        assert info["op"] == "serverInfo", info
        client = cls(ws, info)
        while "/tank/step" not in client.channels or (
            "services" in info["capabilities"] and not client.services
        ):
            client._take(await asyncio.wait_for(ws.recv(), 10))
        return client

    def _take(self, frame: str | bytes) -> None:
        if isinstance(frame, str):
            op = json.loads(frame)
            if op["op"] == "advertise":
                self.channels.update({c["topic"]: c for c in op["channels"]})
            elif op["op"] == "advertiseServices":
                self.services.update({s["name"]: s for s in op["services"]})
            else:
                self.texts.append(op)
        elif frame[0] == 1:
            sub, log_time = struct.unpack_from("<IQ", frame, 1)
            self.messages.append(Received(self.subscriptions[sub], log_time, bytes(frame[13:])))
        else:
            self.texts.append({"op": "binary", "opcode": frame[0], "frame": bytes(frame)})

    async def subscribe(self, *topics: str) -> None:
        """Subscribe to the advertised channels of ``topics``."""
        subs = []
        for topic in topics:
            sub_id = len(self.subscriptions) + 1
            self.subscriptions[sub_id] = topic
            subs.append({"id": sub_id, "channelId": self.channels[topic]["id"]})
        await self.ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))

    async def receive(self, timeout: float) -> bool:
        """Take one frame; False on timeout or when the server closed the connection."""
        try:
            self._take(await asyncio.wait_for(self.ws.recv(), timeout))
        except (TimeoutError, websockets.ConnectionClosed):
            return False
        return True

    async def until_closed(self, timeout: float = 60) -> None:
        """Take frames until the server closes the connection."""
        loop = asyncio.get_running_loop()
        end = loop.time() + timeout
        while loop.time() < end:
            try:
                self._take(await asyncio.wait_for(self.ws.recv(), end - loop.time()))
            except websockets.ConnectionClosed:
                return
        raise AssertionError("the server did not close the connection")

    async def call(
        self, service: str, request: dict[str, Any], call_id: int = 1, timeout: float = 60
    ) -> dict[str, Any]:
        """Call ``service`` with a JSON request: ``{"ok": reply}`` or ``{"failure": message}``."""
        enc = b"json"
        sid = self.services[service]["id"]
        await self.ws.send(
            struct.pack("<BIII", 2, sid, call_id, len(enc)) + enc + json.dumps(request).encode()
        )
        loop = asyncio.get_running_loop()
        end = loop.time() + timeout
        while loop.time() < end:
            frame = await asyncio.wait_for(self.ws.recv(), end - loop.time())
            if isinstance(frame, bytes) and frame[0] == 3:
                _, got_call, n = struct.unpack_from("<III", frame, 1)
                if got_call == call_id:
                    return {"ok": json.loads(frame[13 + n :])}
            elif isinstance(frame, str) and json.loads(frame).get("op") == "serviceCallFailure":
                op = json.loads(frame)
                if op["callId"] == call_id:
                    return {"failure": op["message"]}
            else:
                self._take(frame)
        raise AssertionError(f"no reply to the call of {service}")

    async def close(self) -> None:
        await self.ws.close()
