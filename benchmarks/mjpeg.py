"""A loopback MJPEG-over-HTTP camera (multipart/x-mixed-replace) for tests and benchmarks.

It serves JPEG frames from cv2.imencode at a steady rate on 127.0.0.1 and a free port, as an IP camera
does, and can stall (keep the socket open and send nothing) or end (close it) after a while. Every frame
carries its number in a row of black/white blocks, so a reader can tell which frame it got and, from
`sent_at`, when the server sent it. Torch-free: only the standard library, numpy and OpenCV.
"""

from __future__ import annotations

import threading
import time
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from typing import Callable

import cv2
import numpy as np

BOUNDARY = "cookstateframe"
CODE_BITS = 20  # frame numbers up to about a million: a 30-minute soak at 30 fps sends 54,000
CODE_BLOCK = 16  # pixels per bit block; large enough to survive JPEG at any usual quality


def stamp_frame_number(image: np.ndarray, number: int) -> None:
    """Writes `number` into the top rows of `image` (BGR, at least CODE_BITS * CODE_BLOCK wide), in place."""
    for bit in range(CODE_BITS):
        level = 255 if (number >> bit) & 1 else 0
        image[:CODE_BLOCK, bit * CODE_BLOCK : (bit + 1) * CODE_BLOCK] = level


def read_frame_number(image: np.ndarray) -> int:
    """The number stamp_frame_number wrote, read back from a decoded frame (BGR)."""
    number = 0
    margin = CODE_BLOCK // 4  # the block centres: JPEG blurs the edges between blocks
    for bit in range(CODE_BITS):
        block = image[margin : CODE_BLOCK - margin, bit * CODE_BLOCK + margin : (bit + 1) * CODE_BLOCK - margin]
        if block.mean() > 127:
            number |= 1 << bit
    return number


def pot_frames(width: int = 640, height: int = 480, count: int = 60, seed: int = 0) -> list[np.ndarray]:
    """A short loop of the drawn pot (cookstate's sample) to serve over and over."""
    from cookstate.runtime.frames.drawnpot import draw_pot_frame

    rng = np.random.default_rng(seed)
    frames = []
    for index in range(count):
        frame = draw_pot_frame(index / 10.0, rng)
        if frame.shape[:2] != (height, width):
            frame = cv2.resize(frame, (width, height), interpolation=cv2.INTER_AREA)
        frames.append(frame)
    return frames


class MjpegServer:
    """`with MjpegServer(frames, fps=30, stall_after=1.0) as camera: cv2.VideoCapture(camera.url)`.

    frames: images served in a loop (each stamped with its running number before encoding).
    stall_after: seconds after which the server stops sending but keeps the connection open.
    end_after: seconds after which the server closes the connection (the stream's end of file).
    sent_at: frame number -> time.monotonic() just before the frame was written to the socket.
    """

    def __init__(
        self,
        frames: list[np.ndarray],
        fps: float = 30.0,
        stall_after: float | None = None,
        end_after: float | None = None,
        quality: int = 85,
        clock: Callable[[], float] = time.monotonic,
    ):
        self.fps = float(fps)
        self.stall_after = stall_after
        self.end_after = end_after
        self.sent_at: dict[int, float] = {}
        self.clients = 0
        self._frames = frames
        self._quality = quality
        self._clock = clock
        self._closing = threading.Event()
        self._httpd = ThreadingHTTPServer(("127.0.0.1", 0), self._handler())
        self._httpd.daemon_threads = True
        self.url = f"http://127.0.0.1:{self._httpd.server_address[1]}/stream.mjpg"
        self._thread = threading.Thread(target=self._httpd.serve_forever, name="mjpeg-server", daemon=True)

    def _jpeg(self, number: int) -> bytes:
        image = self._frames[number % len(self._frames)].copy()
        stamp_frame_number(image, number)
        ok, data = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, self._quality])
        assert ok
        return data.tobytes()

    def _stream(self, handler: BaseHTTPRequestHandler) -> None:
        handler.send_response(200)
        handler.send_header("Content-Type", f"multipart/x-mixed-replace; boundary={BOUNDARY}")
        handler.send_header("Cache-Control", "no-cache")
        handler.end_headers()
        self.clients += 1
        started = self._clock()
        number = len(self.sent_at)  # a reconnecting reader continues the numbering
        first = number
        while not self._closing.is_set():
            elapsed = self._clock() - started
            if self.end_after is not None and elapsed >= self.end_after:
                return
            if self.stall_after is not None and elapsed >= self.stall_after:
                self._closing.wait()  # silent, socket open, until the server shuts down
                return
            data = self._jpeg(number)
            part = f"--{BOUNDARY}\r\nContent-Type: image/jpeg\r\nContent-Length: {len(data)}\r\n\r\n".encode()
            # Sent at its slot, encoded before it: a steady rate with no drift, and every frame on time whatever
            # its encode took (a frame that costs less to make must not arrive earlier in its slot than others)
            delay = started + (number - first) / self.fps - self._clock()
            if delay > 0 and self._closing.wait(delay):
                return
            self.sent_at[number] = self._clock()
            try:
                handler.wfile.write(part + data + b"\r\n")
                handler.wfile.flush()
            except (BrokenPipeError, ConnectionResetError):
                return  # the reader went away
            number += 1

    def _handler(self):
        server = self

        class Handler(BaseHTTPRequestHandler):
            protocol_version = "HTTP/1.0"  # one stream per connection, closed by the server at its end

            def do_GET(self):  # noqa: N802 (http.server's name)
                server._stream(self)

            def log_message(self, *args):  # quiet: tests and benchmarks read stderr
                pass

        return Handler

    def start(self) -> "MjpegServer":
        self._thread.start()
        return self

    def close(self) -> None:
        self._closing.set()
        self._httpd.shutdown()
        self._httpd.server_close()
        self._thread.join(timeout=5)

    def __enter__(self) -> "MjpegServer":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.close()
