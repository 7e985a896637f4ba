"""Serve a viewer bundle on this machine (``svbrdf view ASSET``): the standard library's HTTP
server, one folder, no network beyond the chosen address."""
from __future__ import annotations

import functools
import http.server
import threading
from pathlib import Path


class _QuietHandler(http.server.SimpleHTTPRequestHandler):
    """Serves the bundle's folder; no request log on the terminal, no caching of stale bundles."""

    extensions_map = {**http.server.SimpleHTTPRequestHandler.extensions_map,
                      ".js": "text/javascript", ".json": "application/json", ".bin": "application/octet-stream"}

    def log_message(self, format, *args):  # noqa: A002 (the base class's name)
        pass

    def end_headers(self):
        self.send_header("Cache-Control", "no-store")
        super().end_headers()


def start_server(folder: str | Path, port: int = 8000, host: str = "127.0.0.1") -> http.server.ThreadingHTTPServer:
    """Serve ``folder`` in a background thread; ``server.server_address`` gives the bound port
    (``port=0``: any free one). Stop it with ``server.shutdown()``.

    Raises
    ------
    OSError when the address is taken (the message names it).
    """
    handler = functools.partial(_QuietHandler, directory=str(folder))
    try:
        server = http.server.ThreadingHTTPServer((host, port), handler)
    except OSError as error:
        raise OSError(f"cannot serve on {host}:{port}: {error.strerror} (choose another --port)") from None
    threading.Thread(target=server.serve_forever, daemon=True, name="svbrdf-view").start()
    return server


def url_of(server: http.server.ThreadingHTTPServer) -> str:
    """``http://host:port/`` of a running server."""
    host, port = server.server_address[:2]
    return f"http://{host}:{port}/"
