"""Video files via PyAV (FFmpeg)."""

from __future__ import annotations

from dataclasses import dataclass
from fractions import Fraction
from pathlib import Path
from typing import Iterator

import numpy as np
from numpy.typing import NDArray

from .atomic import atomic_path
from .images import to_levels


@dataclass(frozen=True)
class VideoInfo:
    """Size and length of a video stream."""

    width: int
    height: int
    frame_count: int
    fps: float


def probe_video(path: str | Path) -> VideoInfo:
    """Width, height, exact frame count and frame rate of a video's first stream.

    The count is taken by demuxing packets when the container does not state it.

    Raises
    ------
    ValueError
        When the file is not a readable video.
    """
    import av

    try:
        with av.open(str(path)) as container:
            stream = container.streams.video[0]
            width, height = stream.codec_context.width, stream.codec_context.height
            fps = float(stream.average_rate or stream.guessed_rate or 0.0)
            count = sum(1 for packet in container.demux(stream) if packet.size > 0)
    except (av.error.FFmpegError, IndexError, OSError) as exc:
        raise ValueError(f"cannot read video {path}: {exc}") from exc
    return VideoInfo(width, height, count, fps)


def _tag(value, default):
    """A frame's colour tag, or ``default`` where the stream leaves it unspecified."""
    number = int(value) if value is not None else 0
    return default if number in (0, 2) else number   # 0 reserved/unknown, 2 unspecified


def iter_video_codes(path: str | Path) -> Iterator[NDArray[np.float32]]:
    """Decoded frames as RGB code values in [0, 1], (H, W, 3) float32.

    Converted with the stream's tagged matrix and range; an untagged stream
    is taken as BT.709, limited range (SPEC §3).
    """
    import av

    with av.open(str(path)) as container:
        stream = container.streams.video[0]
        for frame in container.decode(stream):
            yield rgb24(frame).astype(np.float32) / np.float32(255.0)


def _exact_scaling() -> int:
    """swscale's flags for colour conversion without bias: accurate rounding and full chroma
    interpolation. Its defaults darken every frame by about one 8-bit level per conversion (-1.1, -1.4,
    -1.2 levels in R, G, B over a courtyard frame's round trip through yuv420p, 0.03 with these): some
    5 % of ``Pa`` in shadows that sit at ~40 levels."""
    from av.video.reformatter import Interpolation as sws

    return int(sws.BILINEAR | sws.ACCURATE_RND | sws.FULL_CHR_H_INT | sws.FULL_CHR_H_INP)


def rgb24(frame) -> NDArray[np.uint8]:
    """A decoded video frame as (H, W, 3) uint8 RGB code values, converted with its tagged matrix and
    range (an untagged one as BT.709, limited range: SPEC §3)."""
    matrix = _tag(frame.colorspace, 1)            # 1 = BT.709
    rng = int(frame.color_range) if int(frame.color_range or 0) in (1, 2) else 1  # 1 = limited
    return frame.reformat(format="rgb24", src_colorspace=matrix, src_color_range=rng, dst_color_range=2,
                          interpolation=_exact_scaling()).to_ndarray()


def yuv420p(img: NDArray[np.uint8]):
    """(H, W, 3) uint8 RGB as a BT.709 limited-range yuv420p ``av.VideoFrame`` (SPEC §3), converted without
    bias (:func:`_exact_scaling`)."""
    import av

    frame = av.VideoFrame.from_ndarray(np.ascontiguousarray(img), format="rgb24")
    return frame.reformat(format="yuv420p", dst_colorspace=1, dst_color_range=1, interpolation=_exact_scaling())


class _NoFrames(Exception):
    """A video closed before its first frame (discards the temporary file)."""


class VideoWriter:
    """H.264 MP4, yuv420p, BT.709 limited range, tagged (SPEC §3).

    ``with VideoWriter(path, fps) as w: w.write(codes)`` with code values in
    [0, 1] or uint8, (H, W, 3) RGB. Written to a temporary file and renamed
    on close, so a failed run never leaves a broken file behind; a run the
    user interrupts (Ctrl-C) keeps a valid video of the frames written, and
    one stopped before its first frame writes no file at all.
    """

    def __init__(self, path: str | Path, fps: float, *, crf: int = 18):
        self.path = Path(path)
        self.fps = fps
        self.crf = crf
        self._ctx = None
        self._container = None
        self._stream = None

    def __enter__(self):
        self._ctx = atomic_path(self.path)
        tmp = self._ctx.__enter__()
        import av

        self._container = av.open(str(tmp), mode="w", format="mp4")
        return self

    def write(self, codes: NDArray) -> None:
        img = to_levels(codes)
        h, w = img.shape[:2]
        if self._stream is None:
            rate = Fraction(self.fps).limit_denominator(1001)
            s = self._container.add_stream("libx264", rate=rate)
            s.width, s.height = w - w % 2, h - h % 2
            s.pix_fmt = "yuv420p"
            s.options = {"crf": str(self.crf)}
            cc = s.codec_context
            cc.colorspace, cc.color_range = 1, 1
            cc.color_primaries, cc.color_trc = 1, 1
            self._stream = s
        frame = yuv420p(img[: self._stream.height, : self._stream.width])
        for packet in self._stream.encode(frame):
            self._container.mux(packet)

    def __exit__(self, exc_type, exc, tb):
        closed = False
        try:
            if self._stream is not None:
                for packet in self._stream.encode():
                    self._container.mux(packet)
            self._container.close()
            closed = True
        finally:
            ctx, self._ctx = self._ctx, None
            if not closed:
                # the encoder or the disk failed while finishing: no broken file over an earlier good one
                ctx.__exit__(_NoFrames, _NoFrames(), None)
            elif self._stream is None:
                # not one frame: no file (an empty MP4 plays nowhere), and an earlier video stays as it was
                ctx.__exit__(_NoFrames, _NoFrames(), None)
            elif exc_type is None or issubclass(exc_type, KeyboardInterrupt):
                # finished, or stopped by the user: the frames written so far make a valid video
                ctx.__exit__(None, None, None)
            else:
                ctx.__exit__(exc_type, exc, tb)
        return False
