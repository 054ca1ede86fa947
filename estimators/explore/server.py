"""A local web server for the app in a thread (the command line, the tests and the benchmark share it)."""

from __future__ import annotations

import logging
import threading
from typing import Any

__all__ = ["AppServer"]


class AppServer:
    """Serve a Dash app with werkzeug's threaded WSGI server on ``host:port`` (port 0: a free one).

    Use as a context manager, or :meth:`start` / :meth:`stop`; :meth:`serve_forever` blocks instead.
    Binds ``127.0.0.1`` unless told otherwise: nothing is opened to the network by default.
    """

    def __init__(self, app: Any, host: str = "127.0.0.1", port: int = 0, *, quiet: bool = True) -> None:
        from werkzeug.serving import make_server

        if not 0 <= int(port) <= 65535:
            raise ValueError(f"port must be in 0..65535, got {port}")
        if quiet:
            logging.getLogger("werkzeug").setLevel(logging.WARNING)
        try:
            self._srv = make_server(host, int(port), app.server, threaded=True)
        except OSError as e:
            raise ValueError(f"cannot listen on {host}:{port}: {e}") from None
        self.host = host
        self.port = int(self._srv.server_port)
        self._thread: threading.Thread | None = None

    @property
    def url(self) -> str:
        host = f"[{self.host}]" if ":" in self.host else self.host
        return f"http://{host}:{self.port}/"

    def start(self) -> AppServer:
        self._thread = threading.Thread(target=self._srv.serve_forever, name="hgplvm-explore", daemon=True)
        self._thread.start()
        return self

    def serve_forever(self) -> None:
        self._srv.serve_forever()

    def stop(self) -> None:
        self._srv.shutdown()
        self._srv.server_close()
        if self._thread is not None:
            self._thread.join(timeout=10)

    def __enter__(self) -> AppServer:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()
