"""A live HTTP server for tests: uvicorn serving an ASGI app on a free loopback port, in a
background thread, for clients that need a real socket (GDAL, OWSLib, a browser)."""

from __future__ import annotations

import socket
import threading
import time
from types import TracebackType

import uvicorn

TIMEOUT_S = 20.0


class LiveServer:
    """`with LiveServer(app) as server:` serves `app` at `server.url` (http://127.0.0.1:PORT)
    until the block ends; the app's lifespan runs at start and stop."""

    def __init__(self, app: object) -> None:
        self.app = app
        self._sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        self._sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        self._sock.bind(("127.0.0.1", 0))
        self.port: int = self._sock.getsockname()[1]
        self.url = f"http://127.0.0.1:{self.port}"
        config = uvicorn.Config(app, log_level="warning", lifespan="on", access_log=False)
        self._server = uvicorn.Server(config)
        self._thread = threading.Thread(
            target=self._server.run, kwargs={"sockets": [self._sock]}, daemon=True
        )

    def __enter__(self) -> LiveServer:
        self._thread.start()
        deadline = time.monotonic() + TIMEOUT_S
        while not self._server.started:
            if not self._thread.is_alive() or time.monotonic() > deadline:
                raise RuntimeError(f"uvicorn did not start on {self.url}")
            time.sleep(0.02)
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self._server.should_exit = True
        self._thread.join(timeout=TIMEOUT_S)
        self._sock.close()
