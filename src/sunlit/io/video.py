"""Video files via PyAV (FFmpeg)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Iterator

import numpy as np
from numpy.typing import NDArray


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


def iter_video_codes(path: str | Path) -> Iterator[NDArray[np.float32]]:
    """Decoded frames as RGB code values in [0, 1], (H, W, 3) float32.

    Conversion uses the stream's tagged matrix and range (FFmpeg's swscale
    defaults to BT.601 for untagged SD and BT.709 is forced for untagged
    streams here).
    """
    import av

    with av.open(str(path)) as container:
        stream = container.streams.video[0]
        for frame in container.decode(stream):
            colorspace = frame.colorspace if frame.colorspace not in (0, 2) else 1  # unspecified -> BT.709
            rgb = frame.to_ndarray(format="rgb24", src_colorspace=colorspace,
                                   src_color_range=frame.color_range or 1)
            yield rgb.astype(np.float32) / np.float32(255.0)
