"""A live source for the stream tests: frames served over HTTP as MJPEG at a fixed pace, the way
an IP camera or a video server sends them (tests/test_stream.py)."""

from __future__ import annotations

import http.server
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager

import cv2
import numpy as np


@contextmanager
def mjpeg_server(frames: list[np.ndarray], fps: float) -> Iterator[str]:
    """The URL of a local HTTP server that sends ``frames`` (RGB) as one MJPEG stream
    (``multipart/x-mixed-replace``) at ``fps`` frames per second, then ends the stream."""
    parts = []
    for rgb in frames:
        ok, jpeg = cv2.imencode(".jpg", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, 95])
        assert ok
        head = f"--frame\r\nContent-Type: image/jpeg\r\nContent-Length: {len(jpeg)}\r\n\r\n".encode()
        parts.append(head + jpeg.tobytes() + b"\r\n")

    class Handler(http.server.BaseHTTPRequestHandler):
        def do_GET(self):
            self.send_response(200)
            self.send_header("Content-Type", "multipart/x-mixed-replace; boundary=frame")
            self.end_headers()
            start = time.perf_counter()
            for i, part in enumerate(parts):  # each frame at its time, as a camera sends it
                time.sleep(max(0.0, start + i / fps - time.perf_counter()))
                try:
                    self.wfile.write(part)
                    self.wfile.flush()
                except (BrokenPipeError, ConnectionResetError):  # the reader stopped
                    return

        def log_message(self, *_):
            pass

    server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), Handler)
    server.daemon_threads = True
    thread = threading.Thread(target=server.serve_forever, daemon=True)
    thread.start()
    try:
        yield f"http://127.0.0.1:{server.server_address[1]}/stream.mjpg"
    finally:
        server.shutdown()
        server.server_close()
