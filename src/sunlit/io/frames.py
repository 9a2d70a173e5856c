"""Reading a bundle's frames (stills or video) as code values."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from .images import HDR_SUFFIXES, read_hdr, read_ldr_codes


def read_frame_codes(frame, video: Path | None = None) -> tuple[NDArray[np.float32], bool]:
    """The frame's pixels and whether they are already linear (an HDR still).

    Parameters
    ----------
    frame : sunlit.scene.Frame
    video : the bundle's video, when the frame is an index into it.

    Returns
    -------
    pixels : (H, W, 3) float32
        Code values in [0, 1] for LDR frames, linear radiance for HDR stills.
    linear : bool
    """
    if frame.file is not None:
        if frame.file.suffix.lower() in HDR_SUFFIXES:
            return read_hdr(frame.file), True
        return read_ldr_codes(frame.file), False
    from .video import iter_video_codes

    for i, codes in enumerate(iter_video_codes(video)):
        if i == frame.video_index:
            return codes, False
    raise ValueError(f"{video}: frame {frame.video_index} not found")
