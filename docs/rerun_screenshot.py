"""Screenshot of a recording's default view in Rerun's web viewer (docs images).

    .venv/bin/python docs/rerun_screenshot.py out/demo/recording.rrd docs/rerun_default_view.png

Hosts Rerun's web viewer with `rerun --serve-web` and the .rrd over HTTP, both on
127.0.0.1 only; the viewer opens the file by URL, so it loads as a file (a recording
streamed through rerun's gRPC proxy would show as live, with a latency figure). Opens
the viewer in headless Chromium (software GL: SwiftShader through WebGL, which needs no
GPU), waits a fixed wall-clock time for it to load and draw, and saves the page as a
PNG, scaled down to `--width` pixels. Needs the `chromium` binary (Debian: `apt-get
install chromium`).

Chromium is driven through its DevTools protocol over a WebSocket, spoken here with the
standard library (a few frames each way) so that nothing beyond the project's own
environment is needed. Only the two process groups started here are stopped, by
their ids.
"""

from __future__ import annotations

import argparse
import base64
import contextlib
import functools
import http.server
import json
import os
import signal
import socket
import struct
import subprocess
import sys
import tempfile
import threading
import time
import urllib.parse
import urllib.request
from pathlib import Path

import cv2
import numpy as np


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _wait_for_port(port: int, timeout_s: float) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        with socket.socket() as s:
            if s.connect_ex(("127.0.0.1", port)) == 0:
                return
        time.sleep(0.2)
    raise TimeoutError(f"nothing listens on 127.0.0.1:{port} after {timeout_s} s")


class DevTools:
    """A minimal client of one DevTools WebSocket (RFC 6455, text frames, client side)."""

    def __init__(self, ws_url: str) -> None:
        url = urllib.parse.urlparse(ws_url)
        self.sock = socket.create_connection((url.hostname, url.port), timeout=60)
        key = base64.b64encode(os.urandom(16)).decode()
        self.sock.sendall((f"GET {url.path} HTTP/1.1\r\nHost: {url.hostname}:{url.port}\r\n"
                           f"Upgrade: websocket\r\nConnection: Upgrade\r\n"
                           f"Sec-WebSocket-Key: {key}\r\nSec-WebSocket-Version: 13\r\n\r\n"
                           ).encode())
        head = b""
        while b"\r\n\r\n" not in head:
            chunk = self.sock.recv(4096)
            if not chunk:
                raise ConnectionError("DevTools closed the WebSocket handshake")
            head += chunk
        if b" 101 " not in head.split(b"\r\n", 1)[0]:
            raise ConnectionError(f"DevTools refused the WebSocket: {head[:200]!r}")
        self._buffer = head.split(b"\r\n\r\n", 1)[1]
        self._next_id = 0

    def _read(self, n: int) -> bytes:
        while len(self._buffer) < n:
            chunk = self.sock.recv(1 << 20)
            if not chunk:
                raise ConnectionError("DevTools closed the WebSocket")
            self._buffer += chunk
        out, self._buffer = self._buffer[:n], self._buffer[n:]
        return out

    def _send(self, text: str) -> None:
        payload = text.encode()
        n = len(payload)
        head = bytes([0x81])  # FIN, text
        if n < 126:
            head += bytes([0x80 | n])
        elif n < 1 << 16:
            head += bytes([0x80 | 126]) + struct.pack(">H", n)
        else:
            head += bytes([0x80 | 127]) + struct.pack(">Q", n)
        mask = os.urandom(4)
        masked = bytes(b ^ mask[i % 4] for i, b in enumerate(payload))
        self.sock.sendall(head + mask + masked)

    def _receive(self) -> str:
        message = b""
        while True:
            b0, b1 = self._read(2)
            n = b1 & 0x7F
            if n == 126:
                n = struct.unpack(">H", self._read(2))[0]
            elif n == 127:
                n = struct.unpack(">Q", self._read(8))[0]
            payload = self._read(n)  # server frames are never masked
            if b0 & 0x0F in (0x9, 0xA):  # ping / pong between fragments
                continue
            message += payload
            if b0 & 0x80:
                return message.decode()

    def call(self, method: str, **params: object) -> dict:
        """Send one command and return its result (events before it are skipped)."""
        self._next_id += 1
        self._send(json.dumps({"id": self._next_id, "method": method, "params": params}))
        while True:
            reply = json.loads(self._receive())
            if reply.get("id") == self._next_id:
                if "error" in reply:
                    raise RuntimeError(f"{method}: {reply['error']}")
                return reply.get("result", {})

    def close(self) -> None:
        self.sock.close()


class _FileHandler(http.server.SimpleHTTPRequestHandler):
    """Static files with CORS allowed: the viewer's page is served from another port."""

    def end_headers(self) -> None:
        self.send_header("Access-Control-Allow-Origin", "*")
        super().end_headers()

    def log_message(self, format: str, *args: object) -> None:
        """No line per request on stderr."""


def _stop(proc: subprocess.Popen) -> None:
    """End the process group `proc` leads (started with `start_new_session`): the
    `rerun` entry point runs the viewer binary as a child, which outlives a signal to
    the entry point alone."""
    try:
        os.killpg(proc.pid, signal.SIGTERM)
    except ProcessLookupError:
        return
    deadline = time.monotonic() + 10
    while time.monotonic() < deadline:
        proc.poll()
        try:
            os.killpg(proc.pid, 0)
        except ProcessLookupError:
            break
        time.sleep(0.2)
    else:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()


def screenshot(rrd: Path, out: Path, *, window: tuple[int, int] = (1600, 1000),
               wait_s: float = 60.0, width: int = 1200, chromium: str = "chromium") -> None:
    """Write `out` (PNG, `width` pixels wide) of `rrd` in Rerun's web viewer."""
    rerun = Path(sys.executable).with_name("rerun")
    web_port, debug_port = _free_port(), _free_port()
    files = http.server.ThreadingHTTPServer(
        ("127.0.0.1", 0), functools.partial(_FileHandler, directory=str(rrd.parent)))
    threading.Thread(target=files.serve_forever, daemon=True).start()
    rrd_url = f"http://127.0.0.1:{files.server_address[1]}/{urllib.parse.quote(rrd.name)}"
    procs: list[subprocess.Popen] = []
    with tempfile.TemporaryDirectory(prefix="eprecon-shot-") as profile:
        try:
            # Given a URL, rerun hosts the viewer only and starts no gRPC server.
            procs.append(subprocess.Popen(
                [str(rerun), "--serve-web", "--bind", "127.0.0.1",
                 "--web-viewer-port", str(web_port), rrd_url],
                stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True))
            _wait_for_port(web_port, 60)
            # WebGL: SwiftShader gives Chromium no WebGPU adapter.
            url = (f"http://127.0.0.1:{web_port}/?url={urllib.parse.quote(rrd_url, safe='')}"
                   f"&renderer=webgl")
            procs.append(subprocess.Popen(
                [chromium, "--headless", "--no-sandbox", "--disable-gpu",
                 "--use-gl=swiftshader", "--enable-unsafe-swiftshader",
                 f"--window-size={window[0]},{window[1]}",
                 "--disable-background-networking", "--disable-component-update",
                 "--disable-sync", "--no-first-run", f"--user-data-dir={profile}",
                 "--remote-debugging-address=127.0.0.1",
                 f"--remote-debugging-port={debug_port}", url],
                stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True))
            _wait_for_port(debug_port, 60)
            pages: list[dict] = []
            deadline = time.monotonic() + 30
            while not pages and time.monotonic() < deadline:
                with urllib.request.urlopen(f"http://127.0.0.1:{debug_port}/json/list",
                                            timeout=10) as r:
                    pages = [t for t in json.load(r) if t.get("type") == "page"]
                time.sleep(0.5)
            if not pages:
                raise RuntimeError("Chromium opened no page")
            tools = DevTools(pages[0]["webSocketDebuggerUrl"])
            try:
                # Compiling the viewer's WebAssembly and decoding the recording take real
                # time (no virtual-time budget covers them): wait in wall-clock time.
                time.sleep(wait_s)
                shot = tools.call("Page.captureScreenshot", format="png")
            finally:
                tools.close()
        finally:
            for proc in reversed(procs):
                _stop(proc)
            files.shutdown()
            files.server_close()
    image = cv2.imdecode(np.frombuffer(base64.b64decode(shot["data"]), np.uint8),
                         cv2.IMREAD_COLOR)
    if image.shape[1] > width:
        height = round(image.shape[0] * width / image.shape[1])
        image = cv2.resize(image, (width, height), interpolation=cv2.INTER_AREA)
    out.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(out), image, [cv2.IMWRITE_PNG_COMPRESSION, 9]):
        raise RuntimeError(f"cannot write {out}")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n", 1)[0])
    parser.add_argument("rrd", type=Path)
    parser.add_argument("out", type=Path)
    parser.add_argument("--wait-s", type=float, default=60.0,
                        help="seconds between opening the page and the screenshot")
    parser.add_argument("--width", type=int, default=1200, help="width of the PNG, pixels")
    parser.add_argument("--chromium", default="chromium")
    args = parser.parse_args(argv)
    screenshot(args.rrd, args.out, wait_s=args.wait_s, width=args.width,
               chromium=args.chromium)
    print(f"{args.out}: {args.out.stat().st_size / 1024:.0f} kB")
    return 0


if __name__ == "__main__":
    sys.exit(main())
