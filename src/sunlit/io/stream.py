"""Live video in and out (SPEC §15): a stream read as it comes, composites encoded as they are made.

Reading and encoding each run in a thread of their own (FFmpeg's decoder and
x264 run outside the GIL), so that the frame loop only ever waits for a
frame. Between the threads are queues of a fixed length that drop their
oldest frame when a newer one comes: a frame that would be late is dropped
and counted, never queued without bound, and memory stays flat.
"""

from __future__ import annotations

import collections
import math
import threading
import time
from dataclasses import dataclass, field
from datetime import datetime, timezone
from fractions import Fraction
from pathlib import Path
from typing import Callable

import numpy as np
from numpy.typing import NDArray

from .atomic import atomic_path, write_text
from .video import _exact_scaling as _exact, rgb24, yuv420p

LOW_DELAY_INPUT = {"analyzeduration": "100000", "fpsprobesize": "0"}   # start at once (no GOP held back while probing)
ENCODER_OPTIONS = {"preset": "ultrafast", "tune": "zerolatency", "crf": "20"}   # x264 for a live output


@dataclass(frozen=True)
class LiveFrame:
    """One decoded frame as it arrived.

    ``codes``: (H, W, 3) uint8 RGB; ``stream_time``: its presentation time in
    the stream (s), ``connection`` the count of the connection it came in and
    ``connection_start`` the stream time of that connection's first frame (a
    reconnected stream starts its clock again); ``arrived``:
    ``time.monotonic()`` when it was decoded; ``wall``: the UTC time then.
    """

    codes: NDArray[np.uint8]
    stream_time: float
    connection: int
    connection_start: float
    arrived: float
    wall: datetime


class DropQueue:
    """A queue of at most ``size`` items where a put onto a full queue drops the oldest (counted)."""

    def __init__(self, size: int):
        self._items: collections.deque = collections.deque()
        self.size = size
        self.dropped = 0
        self.closed = False
        self._cond = threading.Condition()

    def put(self, item) -> None:
        with self._cond:
            if len(self._items) >= self.size:
                self._items.popleft()
                self.dropped += 1
            self._items.append(item)
            self._cond.notify()

    def get(self, timeout: float | None = None):
        """The oldest item; None when closed and empty, or after ``timeout`` seconds without one."""
        with self._cond:
            if not self._cond.wait_for(lambda: self._items or self.closed, timeout):
                return None
            return self._items.popleft() if self._items else None

    def close(self) -> None:
        with self._cond:
            self.closed = True
            self._cond.notify_all()


@dataclass
class Backoff:
    """Waits between attempts to (re)open a stream: ``first`` seconds, times ``factor`` each time, at most
    ``cap``; ``give_up`` seconds of failing before the first frame end the attempt (a URL that never
    answers), while a stream that has given frames is reopened until the run ends."""

    first: float = 0.5
    factor: float = 2.0
    cap: float = 10.0
    give_up: float = 30.0

    def delays(self):
        d = self.first
        while True:
            yield d
            d = min(d * self.factor, self.cap)


def is_file_input(url: str) -> bool:
    """A local file (played at its own pace, and its end is the end of the run) rather than a stream."""
    return "://" not in url or url.startswith("file:")


@dataclass
class SourceStats:
    """What the reader met: frames decoded, connections made, and each drop or failure as a line."""

    frames: int = 0
    connections: int = 0
    events: collections.deque = field(default_factory=lambda: collections.deque(maxlen=100))   # the last 100


class LiveSource:
    """Frames of ``url`` (anything FFmpeg opens) decoded in a thread into a :class:`DropQueue`.

    A stream that ends or fails is reopened after the :class:`Backoff`'s waits, each logged; a
    local file plays at its own frame rate and its end closes the queue. ``error`` holds why the
    source stopped when it never gave a frame within ``backoff.give_up`` seconds.

    The queue holds what arrives in ``slack_s`` seconds at the stream's frame rate (at least
    ``queue`` frames): a frame may wait that long for the loop, whatever the rate, and no longer.
    """

    def __init__(self, url: str, *, backoff: Backoff | None = None, queue: int = 2, slack_s: float = 0.07,
                 read_timeout: float = 5.0, log: Callable[[str], None] = print):
        self.url = url
        self.backoff = backoff or Backoff()
        self.frames = DropQueue(queue)
        self.min_queue, self.slack_s = queue, slack_s
        self.rate: float | None = None          # the stream's frame rate, once opened
        self._got = 0                           # frames of the current connection (kept if it fails)
        self.read_timeout = read_timeout
        self.log = log
        self.stats = SourceStats()
        self.error: str | None = None
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="sunlit-live-reader", daemon=True)

    def start(self) -> "LiveSource":
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(timeout=self.read_timeout + 2.0)
        self.frames.close()

    @property
    def dropped(self) -> int:
        return self.frames.dropped

    def _run(self) -> None:
        try:
            self._read_until_stopped()
        finally:
            self.frames.close()

    def _read_until_stopped(self) -> None:
        delays = self.backoff.delays()
        failing_since = time.monotonic()
        while not self._stop.is_set():
            self._got = 0
            try:
                self._read_connection()
                why = "the stream ended"
            except Exception as exc:           # any FFmpeg or socket failure: the stream's, not the run's
                why = f"{type(exc).__name__}: {exc}"
            got = self._got
            if is_file_input(self.url) and not Path(self.url.removeprefix("file:")).exists():
                self.error = "no such file"
                return
            if is_file_input(self.url) and got:
                return                         # a file played to its end
            if got:
                delays, failing_since = self.backoff.delays(), time.monotonic()
            elif self.stats.frames == 0 and time.monotonic() - failing_since > self.backoff.give_up:
                self.error = (f"no frame after {self.backoff.give_up:g} s of trying "
                              f"({why}); is the camera or server up, and the URL right?")
                return
            wait = next(delays)
            self.stats.events.append(f"{datetime.now(timezone.utc).isoformat()} {why}; reopening in {wait:g} s")
            self.log(f"sunlit live: {self.url}: {why}; reopening in {wait:g} s")
            if self._stop.wait(wait):
                return

    def _read_connection(self) -> None:
        """Decode one connection's frames into the queue, counting them in ``_got``."""
        import av

        with av.open(self.url, timeout=(self.backoff.give_up, self.read_timeout),
                     options=LOW_DELAY_INPUT) as container:
            stream = container.streams.video[0]
            stream.thread_type = "SLICE"        # no frame delay (frame threading holds frames back)
            rate = float(stream.average_rate or stream.guessed_rate or 0.0)
            self.rate = rate or None
            self.frames.size = max(self.min_queue, round(rate * self.slack_s))
            self.stats.connections += 1
            paced = is_file_input(self.url)
            t_start = time.monotonic()
            first = None
            for frame in container.decode(stream):
                if self._stop.is_set():
                    break
                t = float(frame.time) if frame.time is not None else self._got / float(stream.average_rate or 25)
                first = t if first is None else first
                if paced:                      # a file at its own pace
                    ahead = t - first - (time.monotonic() - t_start)
                    if ahead > 0:
                        time.sleep(ahead)
                codes = rgb24(frame)
                self.frames.put(LiveFrame(codes, t, self.stats.connections, first, time.monotonic(),
                                          datetime.now(timezone.utc)))
                self._got += 1
                self.stats.frames += 1


class LatencyHistogram:
    """Latencies in ``BIN_MS`` bins up to ``LIMIT_MS`` (and the maximum exactly): percentiles over a run of
    any length in a fixed few kilobytes."""

    BIN_MS = 0.5
    LIMIT_MS = 5000.0

    def __init__(self):
        self.counts = np.zeros(int(self.LIMIT_MS / self.BIN_MS) + 1, np.int64)
        self.max_ms = 0.0

    def add(self, ms: float) -> None:
        self.counts[min(int(ms / self.BIN_MS), len(self.counts) - 1)] += 1
        self.max_ms = max(self.max_ms, ms)

    def percentile(self, q: float) -> float | None:
        n = int(self.counts.sum())
        if not n:
            return None
        k = int(np.searchsorted(np.cumsum(self.counts), math.ceil(q / 100.0 * n)))
        return min((k + 1) * self.BIN_MS, self.max_ms)        # the bin's upper edge

    def summary(self) -> dict:
        """``p50``, ``p99`` and ``max`` in ms (SPEC §15's ``latency_ms``), and the count."""
        return {"p50": self.percentile(50), "p99": self.percentile(99),
                "max": self.max_ms if self.counts.any() else None, "count": int(self.counts.sum())}


@dataclass
class OutputStats:
    """Frames encoded and the histogram of their latencies from arrival to the muxer (ms)."""

    frames: int = 0
    latency: LatencyHistogram = field(default_factory=LatencyHistogram)


class SegmentWriter:
    """Composites encoded in a thread: rolling MP4 segments of ``segment_seconds`` (``DIR/segments/NNNNNN.mp4``,
    listed with their times in ``DIR/segments.csv``), and the latest frame as ``DIR/latest.jpg`` about once a
    second. A segment is listed once the next begins (the last on close); segments are fragmented MP4, so
    one cut short by a killed process plays up to its last fragment.

    ``put(codes, arrived)``: (H, W, 3) uint8 RGB and the frame's arrival (``time.monotonic()``); the
    latency is counted when its packet is written.
    """

    LATEST_EVERY_S = 1.0

    def __init__(self, out_dir: Path, fps: float, *, segment_seconds: float = 60.0, queue: int = 4,
                 latest: bool = True, encoder: dict | None = None, append: bool = False):
        self.out_dir = Path(out_dir)
        self.append = append              # go on after DIR's segments (a resumed run) instead of replacing them
        self._earlier = ""                # with append: segments.csv's lines from before, listed first
        self.started = False
        self.fps = fps
        self.segment_seconds = segment_seconds
        self.latest = latest
        self.encoder = dict(encoder or ENCODER_OPTIONS)
        self.queue = DropQueue(queue)
        self.stats = OutputStats()
        self.error: BaseException | None = None
        self._thread = threading.Thread(target=self._run, name="sunlit-live-writer", daemon=True)

    def start(self) -> "SegmentWriter":
        self.started = True
        self._thread.start()
        return self

    def put(self, codes: NDArray[np.uint8], arrived: float) -> None:
        self.queue.put((codes, arrived))

    def close(self) -> None:
        self.queue.close()
        if self.started:
            self._thread.join()

    @property
    def dropped(self) -> int:
        return self.queue.dropped

    def _open(self, width: int, height: int):
        import av

        seg = self.out_dir / "segments"
        seg.mkdir(parents=True, exist_ok=True)
        listed = self.out_dir / "segments.csv"
        first = 0
        if self.append:               # a resumed run: number on, and list the earlier segments first
            first = len(list(seg.glob("[0-9]*.mp4")))
            self._earlier = listed.read_text() if listed.is_file() else ""
        container = av.open(str(seg / "%06d.mp4"), mode="w", format="segment",
                            options={"segment_time": f"{self.segment_seconds:g}", "segment_format": "mp4",
                                     "reset_timestamps": "1", "segment_list": str(listed),
                                     "segment_list_type": "csv", "segment_list_flags": "live",
                                     "segment_start_number": str(first),
                                     # fragmented: a segment cut short (the process killed) still plays
                                     "segment_format_options": "movflags=+frag_keyframe+empty_moov+default_base_moof"})
        s = container.add_stream("libx264", rate=Fraction(self.fps).limit_denominator(1001))
        s.width, s.height = width - width % 2, height - height % 2
        s.pix_fmt = "yuv420p"
        s.options = {**self.encoder, "g": str(max(1, round(self.fps)))}   # a key frame a second: segments cut there
        cc = s.codec_context
        cc.colorspace, cc.color_range, cc.color_primaries, cc.color_trc = 1, 1, 1, 1   # BT.709, limited
        s.time_base = cc.time_base = Fraction(1, 90000)        # frames at their arrival times, however close
        return container, s

    def _run(self) -> None:

        container = stream = None
        last_latest = -1e9
        t0 = None
        last_pts = -1
        pending: collections.deque = collections.deque()
        try:
            while True:
                item = self.queue.get()
                if item is None:
                    break
                codes, arrived = item
                if container is None:
                    container, stream = self._open(codes.shape[1], codes.shape[0])
                    t0 = arrived
                frame = yuv420p(codes[: stream.height, : stream.width])
                pts = max(int(round((arrived - t0) * 90000)), last_pts + 1)   # real time: drops leave gaps
                frame.pts = last_pts = pts
                frame.time_base = Fraction(1, 90000)
                pending.append(arrived)
                for packet in stream.encode(frame):
                    container.mux(packet)
                    self._done(pending)
                if self.latest and arrived - last_latest >= self.LATEST_EVERY_S:
                    self._write_latest(codes)
                    last_latest = arrived
            if stream is not None:
                for packet in stream.encode():
                    container.mux(packet)
                    self._done(pending)
        except BaseException as exc:           # kept for the loop to report; the run's rows are not lost
            self.error = exc
        finally:
            if container is not None:
                container.close()
            if self._earlier:
                listed = self.out_dir / "segments.csv"
                write_text(listed, self._earlier + (listed.read_text() if listed.is_file() else ""))

    def _done(self, pending: collections.deque) -> None:
        if pending:
            self.stats.latency.add((time.monotonic() - pending.popleft()) * 1e3)
            self.stats.frames += 1

    def _write_latest(self, codes: NDArray[np.uint8]) -> None:
        import cv2

        ok, buf = cv2.imencode(".jpg", np.ascontiguousarray(codes[..., ::-1]), [cv2.IMWRITE_JPEG_QUALITY, 90])
        if ok:
            with atomic_path(self.out_dir / "latest.jpg") as tmp:
                tmp.write_bytes(buf.tobytes())


def serve_file(path: str | Path, port: int, *, rate: float, seconds: float, host: str = "127.0.0.1") -> None:
    """Stream a video file's packets (no re-encoding) as MPEG-TS over TCP at ``rate`` frames a second,
    looping it, for ``seconds``: a camera for benchmarks and tests. Listens on ``host:port`` and blocks
    until a reader connects (run it in a process of its own: PyAV's listen holds the interpreter)."""
    import av

    with av.open(str(path)) as probe:
        packets = [p for p in probe.demux(probe.streams.video[0]) if p.size > 0]
        codec = probe.streams.video[0]
        template = dict(codec_name=codec.codec_context.name, width=codec.width, height=codec.height,
                        extradata=codec.codec_context.extradata)
    out = av.open(f"tcp://{host}:{port}", "w", format="mpegts",
                  options={"listen": "1", "flush_packets": "1", "max_delay": "0"})   # each frame sent as muxed
    try:
        stream = out.add_stream(template["codec_name"], rate=Fraction(rate).limit_denominator(1001))
        stream.width, stream.height = template["width"], template["height"]
        stream.codec_context.extradata = template["extradata"]
        stream.time_base = Fraction(1, 90000)
        packets.sort(key=lambda p: p.dts if p.dts is not None else 0)
        n_total = int(seconds * rate)
        t_start = None                  # the clock starts at the first packet: the reader is there then
        for k in range(n_total):
            src = packets[k % len(packets)]
            pkt = av.Packet(bytes(src))
            pkt.stream = stream
            pkt.pts = pkt.dts = int(round(k * 90000 / rate))
            pkt.time_base = Fraction(1, 90000)
            pkt.is_keyframe = src.is_keyframe
            if t_start is not None:
                wait = k / rate - (time.monotonic() - t_start)
                if wait > 0:
                    time.sleep(wait)
            try:
                out.mux(pkt)
            except (av.error.FFmpegError, OSError):     # the reader went away: the camera's stream ends
                return
            t_start = time.monotonic() if t_start is None else t_start
    finally:
        try:
            out.close()
        except Exception:   # the reader went away: nothing to finish
            pass


def encode_fixture(frames: list[NDArray[np.uint8]], path: str | Path, *, fps: float, lossless: bool = False) -> Path:
    """An H.264 MPEG-TS of ``frames`` (uint8 RGB) with a key frame a second (as IP cameras send), for
    :func:`serve_file` (which starts every connection at the first). ``lossless``: 4:4:4 at quantiser 0, so
    that what a reader decodes is the frames to a level (a test of what comes after the codec)."""
    import av

    path = Path(path)
    with av.open(str(path), "w", format="mpegts") as out:
        s = out.add_stream("libx264", rate=Fraction(fps).limit_denominator(1001))
        h, w = frames[0].shape[:2]
        s.width, s.height, s.pix_fmt = w - w % 2, h - h % 2, "yuv444p" if lossless else "yuv420p"
        s.options = {"preset": "veryfast", "g": str(max(1, round(fps))), "bf": "0",
                     **({"qp": "0"} if lossless else {"crf": "18"})}
        cc = s.codec_context
        cc.colorspace, cc.color_range, cc.color_primaries, cc.color_trc = 1, 1, 1, 1
        for img in frames:
            img = img[: s.height, : s.width]
            frame = yuv420p(img) if not lossless else av.VideoFrame.from_ndarray(np.ascontiguousarray(img), "rgb24") \
                .reformat(format="yuv444p", dst_colorspace=1, dst_color_range=1, interpolation=_exact())
            for p in s.encode(frame):
                out.mux(p)
        for p in s.encode():
            out.mux(p)
    return path


__all__ = ["LiveFrame", "DropQueue", "LatencyHistogram", "Backoff", "LiveSource", "SegmentWriter", "serve_file", "encode_fixture",
           "is_file_input", "ENCODER_OPTIONS"]
