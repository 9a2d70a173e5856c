"""The one reader of a bundle's frames (stills or video), as the camera's code values.

Everything online works on code values in [0, 1] (SPEC §6.1: the estimator
decodes them with the camera's tone curve). An HDR still is encoded with that
tone curve on reading, so that every consumer sees one kind of frame; what it
holds above code value 1 clips there and is rejected as saturated, as on an
LDR camera.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Iterator

import numpy as np
from numpy.typing import NDArray

from .images import HDR_SUFFIXES, ToneCurve, read_hdr, read_ldr_codes
from .video import iter_video_codes

FrameCodes = tuple[Any, "NDArray[np.float32] | None", "str | None"]   # (frame, codes or None, why not)


def read_still(path: Path, tone_curve: ToneCurve) -> NDArray[np.float32]:
    """Code values (H, W, 3) float32 in [0, 1] of a still: read (LDR) or encoded (HDR)."""
    if Path(path).suffix.lower() in HDR_SUFFIXES:
        return tone_curve.encode(read_hdr(path))
    return read_ldr_codes(path)


class FrameSource:
    """A bundle's frames as code values.

    Parameters
    ----------
    frames : sunlit.scene.Frames
        The frames (each with ``index``, ``time``, ``file`` or ``video_index``) and the video.
    tone_curve : ToneCurve
        The camera's (HDR stills are encoded with it).
    size : (width, height)
        The camera's; a still of another size is the frame's error.
    """

    def __init__(self, frames, tone_curve: ToneCurve, size: tuple[int, int]):
        self.frames = frames.frames
        self.video: Path | None = frames.video
        self.tone_curve = tone_curve
        self.size = size

    def __len__(self) -> int:
        return len(self.frames)

    def read_still(self, frame: Any) -> tuple[NDArray[np.float32] | None, str | None]:
        """A still frame's code values, or None and why not (any decoder failure is the frame's problem,
        not the run's)."""
        try:
            codes = read_still(frame.file, self.tone_curve)
            if codes.shape[:2] != (self.size[1], self.size[0]):
                raise ValueError(f"size {codes.shape[1]}x{codes.shape[0]}")
            return codes, None
        except Exception as exc:
            return None, f"{frame.file.name}: {exc}"

    def __iter__(self) -> Iterator[FrameCodes]:
        """Each frame in order with its code values (or None and the reason when it cannot be read)."""
        if self.video is None:
            for fr in self.frames:
                yield (fr, *self.read_still(fr))
            return
        decoded = iter_video_codes(self.video)
        for fr in self.frames:
            try:
                yield fr, next(decoded), None
            except StopIteration:
                yield fr, None, "video ended early"
            except Exception as exc:
                yield fr, None, str(exc)

    def first(self) -> tuple[NDArray[np.float32] | None, str | None]:
        """The first frame's code values, or None and why not."""
        if self.video is None:
            return self.read_still(self.frames[0])
        _, codes, error = next(iter(self))
        return codes, error


class FrameReader:
    """Frames by index, for the viewer: stills read on demand, a video decoded forward
    (and opened again to go back); the last ``keep`` frames are kept."""

    def __init__(self, source: FrameSource, *, keep: int = 16):
        self.source = source
        self.keep = keep
        self._cache: dict[int, tuple[NDArray | None, str | None]] = {}
        self._stream: Iterator | None = None
        self._next = 0

    def __len__(self) -> int:
        return len(self.source)

    def read(self, index: int) -> tuple[NDArray | None, str | None]:
        """Code values (H, W, 3) float32 in [0, 1] of frame ``index``, or None and why not."""
        if index in self._cache:
            return self._cache[index]
        if self.source.video is None:
            got = self.source.read_still(self.source.frames[index])
        else:
            if self._stream is None or index < self._next:
                self._stream, self._next = iter(self.source), 0
            while True:
                _, codes, error = next(self._stream)
                self._next += 1
                if self._next - 1 == index:
                    got = (codes, error)
                    break
        self._cache[index] = got
        while len(self._cache) > self.keep:
            self._cache.pop(next(iter(self._cache)))
        return got

