"""viser's wire protocol, spoken by the tests as a browser tab (or an attacker's page) would:
msgpack-encoded messages over a WebSocket with viser's versioned subprotocol."""

from __future__ import annotations

import asyncio
import time

import msgspec
import viser
import zstandard
import websockets
from viser import _messages as messages

__all__ = ["CAMERA", "PROTOCOL", "wire", "connect", "wait_for", "decode", "GuiLog"]

PROTOCOL = [f"viser-v{viser.__version__}"]
"""The subprotocol viser's client offers (viser refuses another version's)."""

CAMERA = messages.ViewerCameraMessage(  # a tab counts as connected from its first camera message
    wxyz=(1.0, 0.0, 0.0, 0.0), position=(1.0, 1.0, 1.0), fov=1.0, near=0.01, far=100.0, image_height=480,
    image_width=640, look_at=(0.0, 0.0, 0.0), up_direction=(0.0, 0.0, 1.0))


def wire(message) -> bytes:
    """``message`` as viser's client sends it."""
    return msgspec.msgpack.encode(message.as_serializable_dict())


def connect(url: str, **kwargs):
    """A WebSocket to viser at ``url`` (``origin=``, ``additional_headers=`` as a browser sends them)."""
    return websockets.connect(url, subprotocols=PROTOCOL, max_size=None, close_timeout=0.5, proxy=None, **kwargs)


async def wait_for(predicate, what: str, timeout_s: float = 10.0) -> None:
    """Poll ``predicate`` on the event loop until it holds; fail after ``timeout_s``."""
    deadline = time.monotonic() + timeout_s
    while not predicate():
        assert time.monotonic() < deadline, f"timed out waiting for {what}"
        await asyncio.sleep(0.02)


def decode(frame: bytes) -> list[dict]:
    """The messages of one frame viser sent (sizes, zstd-compressed msgpack, binary buffers)."""
    size, compressed = int.from_bytes(frame[:8], "little"), int.from_bytes(frame[8:16], "little")
    inner = zstandard.ZstdDecompressor().decompress(frame[16:16 + compressed], max_output_size=size)
    return list(msgspec.msgpack.decode(inner)["messages"])


class GuiLog:
    """What a tab has been told about the GUI: each input's uuid by label (folders and text left
    out), its properties as shown, and every update."""

    def __init__(self) -> None:
        self.uuids: dict[str, str] = {}
        self.props: dict[str, dict] = {}  # each input's properties as this tab shows them
        self.updates: list[tuple[str, dict]] = []

    def take(self, frame: bytes) -> None:
        for message in decode(frame):
            kind = message.get("type", "")
            props = message.get("props") if isinstance(message.get("props"), dict) else {}
            if kind.startswith("Gui") and "label" in props and "uuid" in message and "value" in message:  # inputs
                self.uuids.setdefault(props["label"], message["uuid"])
                self.props[message["uuid"]] = dict(props, value=message.get("value"))
            if kind == "GuiUpdateMessage":
                self.updates.append((message["uuid"], dict(message["updates"])))
                self.props.setdefault(message["uuid"], {}).update(message["updates"])

    async def read_until(self, ws, predicate, what: str, timeout_s: float = 30.0) -> None:
        """Read ``ws``'s frames until ``predicate(self)`` holds; fail after ``timeout_s``."""
        deadline = time.monotonic() + timeout_s
        while not predicate(self):
            remaining = deadline - time.monotonic()
            assert remaining > 0, f"timed out waiting for {what}"
            try:
                frame = await asyncio.wait_for(ws.recv(), timeout=remaining)
            except TimeoutError:
                continue
            if isinstance(frame, bytes):
                self.take(frame)
