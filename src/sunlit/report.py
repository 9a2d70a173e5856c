"""Plots and map figures (PNG) for the offline report."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from .estimate import SAMPLE_AMBIENT, SAMPLE_DIRECT, SAMPLE_REJECTED, Samples
from .geometry import RayCaster, sun_visibility
from .io.atomic import atomic_path, write_text
from .io.frames import FrameSource
from .io.images import ToneCurve, write_png
from .solar import sun_direction
from .tolerances import tol

if TYPE_CHECKING:                      # report is imported by prepare() itself: these only for the hints
    from matplotlib.figure import Figure

    from .prepare import Prepared, ViewMaps
    from .scene import Scene

SRGB = ToneCurve("srgb")
SKY_COLOUR = np.array([0.35, 0.55, 0.85], dtype=np.float32)


def _colormap(values: NDArray, lo: float = 0.0, hi: float = 1.0, name: str = "viridis") -> NDArray:
    from matplotlib import colormaps

    v = np.clip((np.nan_to_num(values, nan=lo) - lo) / max(hi - lo, tol.tiny), 0, 1)
    out = colormaps[name](v)[..., :3].astype(np.float32)
    out[~np.isfinite(values)] = SKY_COLOUR
    return out


def map_images(view: ViewMaps) -> dict[str, NDArray[np.float32]]:
    """Display images (H, W, 3) in [0, 1] for every map of a view (sky drawn blue)."""
    sky = ~np.isfinite(view.depth)
    albedo = SRGB.encode(np.nan_to_num(view.albedo))
    albedo[sky] = SKY_COLOUR
    normal = np.clip(0.5 + 0.5 * np.nan_to_num(view.normal), 0, 1)
    normal[sky] = 0.0
    pos = view.position
    lo = np.nanpercentile(pos.reshape(-1, 3), 2, axis=0) if np.isfinite(pos).any() else np.zeros(3)
    hi = np.nanpercentile(pos.reshape(-1, 3), 98, axis=0) if np.isfinite(pos).any() else np.ones(3)
    position = np.clip((np.nan_to_num(pos) - lo) / np.maximum(hi - lo, tol.min_scale), 0, 1)
    position[sky] = 0.0
    depth = view.depth.astype(np.float64)
    finite = np.isfinite(depth)
    dmax = float(np.percentile(depth[finite], 98)) if finite.any() else 1.0
    return {
        "albedo": albedo,
        "normal": normal,
        "position": position,
        "depth": _colormap(np.where(finite, depth, np.nan), 0.0, dmax, "magma"),
        "sky_visibility": _colormap(view.sky_visibility),
        "sun_visibility": _colormap(view.sun_visibility, name="gray"),
    }


def shadow_overlay(frame_linear: NDArray, sun_visibility: NDArray) -> NDArray[np.float32]:
    """The frame with the computed shadow map drawn over it: shadow tinted, edges red."""
    img = SRGB.encode(frame_linear)
    s = np.nan_to_num(sun_visibility, nan=1.0)
    shadow = s < tol.sunlit
    out = img.copy()
    out[shadow] = 0.6 * out[shadow] + 0.4 * np.array([0.1, 0.2, 0.9])
    edge = np.zeros_like(shadow)
    edge[:, 1:] |= shadow[:, 1:] != shadow[:, :-1]
    edge[1:] |= shadow[1:] != shadow[:-1]
    out[edge] = [1.0, 0.1, 0.1]
    return out


def sun_measurement_overlay(radiance: NDArray, lit_used: NDArray, shadow_used: NDArray, *,
                            scale: int = 2) -> NDArray[np.float32]:
    """The panorama in grey with the pixels the sun's measurement used: lit yellow, shadowed cyan.

    Enlarged ``scale`` times (nearest) so that single pixels stay visible.
    """
    grey = SRGB.encode(radiance / max(float(np.percentile(radiance, 99)), tol.min_scale) * 0.8).mean(axis=-1)
    out = np.repeat(grey[..., None], 3, axis=-1) * 0.7
    out[lit_used] = [1.0, 0.85, 0.1]
    out[shadow_used] = [0.1, 0.85, 1.0]
    return np.repeat(np.repeat(out, scale, axis=0), scale, axis=1).astype(np.float32)


def overview_figure(images: dict[str, NDArray], path: Path, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = list(images)
    cols = 3
    rows = int(np.ceil(len(names) / cols))
    h, w = next(iter(images.values())).shape[:2]
    fig, axes = plt.subplots(rows, cols, figsize=(cols * 4.2, rows * 4.2 * h / w + 0.6), squeeze=False)
    for ax, name in zip(axes.ravel(), names):
        ax.imshow(images[name], interpolation="nearest")
        ax.set_title(name, fontsize=9)
        ax.axis("off")
    for ax in axes.ravel()[len(names):]:
        ax.axis("off")
    fig.suptitle(title)
    _save_figure(fig, path, dpi=110)


def _save_figure(fig, path: Path, *, dpi: int) -> None:
    """Save a matplotlib figure as PNG atomically and close it."""
    import matplotlib.pyplot as plt

    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=dpi, format="png")
    plt.close(fig)


def _shadow_over_first_frame(scene, prep, out_dir: Path, caster: RayCaster) -> Path | None:
    """The alignment check: the camera's shadow map at the first frame's time over that frame
    (``shadow_over_frame0.png``; None when the frame cannot be read: the run reports it)."""
    cam = scene.camera.camera
    codes, _ = FrameSource(scene.frames, scene.camera.tone_curve, (cam.width, cam.height)).first()
    if codes is None:
        return None
    first = scene.frames.frames[0]
    sun = sun_direction([first.time], scene.site.latitude, scene.site.longitude, scene.site.elevation_m)[0]
    view = prep.camera
    surface = np.isfinite(view.depth)
    s = np.full(surface.shape, np.nan, np.float32)
    if surface.any():
        s[surface] = sun_visibility(caster, view.position[surface], view.normal[surface], sun)
    p = out_dir / "shadow_over_frame0.png"
    write_png(p, shadow_overlay(scene.camera.tone_curve.decode(codes), s))
    return p


def prepare_report(scene: Scene, prep: Prepared, out_dir: Path, *, caster: RayCaster) -> list[Path]:
    """Write a PNG of every map of both views, an overview sheet per view, the shadow
    map at the first frame's time over that frame, and ``prepare.txt``.

    ``caster`` is the site's ray-casting scene that ``prepare`` made the maps with (the
    report casts the first frame's shadow rays through it, and builds none of its own).
    """
    out_dir = Path(out_dir)
    written = []
    for view_name, view in (("envmap", prep.envmap), ("camera", prep.camera)):
        images = map_images(view)
        for name, img in images.items():
            p = out_dir / f"{view_name}_{name}.png"
            write_png(p, img)
            written.append(p)
        p = out_dir / f"{view_name}_maps.png"
        overview_figure(images, p, f"{view_name} maps")
        written.append(p)
    pano = scene.envmap.radiance
    write_png(out_dir / "envmap_radiance.png",
              SRGB.encode(pano / max(float(np.percentile(pano, 99)), tol.min_scale) * 0.8))
    if prep.sun_pixels is not None:
        p = out_dir / "sun_measurement.png"
        write_png(p, sun_measurement_overlay(pano, *prep.sun_pixels))
        written.append(p)
    shadow = _shadow_over_first_frame(scene, prep, out_dir, caster)
    if shadow is not None:
        written.append(shadow)
    lines = [f"sunlit prepare report for {scene.root}",
             f"sun irradiance at capture ({prep.sun_irradiance_source}): "
             + ", ".join(f"{x:.4g}" for x in prep.sun_irradiance),
             "sun direction at capture (ENU): " + ", ".join(f"{x:.4f}" for x in prep.sun_dir_capture)]
    lines += found_lines(prep.info)
    for k, v in prep.info.items():
        lines.append(f"{k}: {v}")
    write_text(out_dir / "prepare.txt", "\n".join(lines) + "\n")
    return written


def found_lines(info: dict[str, Any]) -> list[str]:
    """What ``prepare`` found that the scene file left to it, a line each: the panorama's heading
    (``heading_deg = "auto"``) and the camera's pose correction (``[camera] refine_pose``).

    ``info`` is ``Prepared.info``. Its records are read defensively (a key missing from an older
    cache is left out of the line; residuals and uncertainties are shown when there).
    """
    lines = []
    heading = info.get("heading") or {}
    if heading.get("source", "given") != "given" and heading.get("heading_deg") is not None:
        lines.append(_heading_line(heading))
    pose = info.get("pose_correction")
    if pose:
        lines.append(_pose_line(pose, info.get("warnings", [])))
    return lines


def _heading_line(heading: dict[str, Any]) -> str:
    spread = heading.get("heading_uncertainty_deg")
    contrast = heading.get("contrast")
    by = heading.get("found_by", "shadows") if heading.get("source") == "auto" else heading["source"]
    if by == "shadows":
        how = "found from the capture's shadows" + (f", contrast {contrast:.2f}" if contrast is not None else "")
    elif by == "skyline":
        how = "found from the panorama's skyline" + (f", the shadows' contrast {contrast:.2f} too low"
                                                     if contrast is not None else "")
    else:
        how = f"found by {by}"
    spread_text = f" +- {spread:.1f}" if spread is not None else ""
    return f"heading: {heading['heading_deg']:.1f} deg{spread_text} ({how})"


def _pose_line(pose: dict[str, Any], warnings: list[str]) -> str:
    angle, moved = pose.get("angle_deg"), pose.get("shift_m")
    detail = []
    if pose.get("shift_px") is not None:
        detail.append("shift " + ", ".join(f"{x:.1f}" for x in pose["shift_px"]) + " px")
    if pose.get("roll_deg") is not None:
        detail.append(f"roll {pose['roll_deg']:.2f} deg")
    how = [_quantity(k, v) for k, v in pose.items() if k.startswith("residual")]
    spread = [f"{_numbers(v)} {k.rpartition('_')[2]}" for k, v in pose.items()     # all 0: not estimated
              if k.startswith("uncertainty_") and np.any(np.asarray(v, dtype=float) != 0)]
    if spread:
        how.append("uncertainty " + " / ".join(spread))
    how += [f"{pose[k]} {what}" for k, what in (("edge_points", "edge points"), ("frames", "frames"))
            if pose.get(k) is not None]
    if pose.get("correlation") is not None:           # the record of an older refine_pose
        how.append(f"correlation {pose['correlation']:.2f}")
    how_text = f", {', '.join(how)}" if how else ""
    if pose.get("applied", angle is not None):
        turned = f"turned by {angle:.2f} deg" if angle is not None else "corrected"
        if moved is not None and any(moved):
            turned += f", moved {float(np.linalg.norm(moved)):.2f} m"
        return f"camera pose: {turned}" + (f" ({', '.join(detail)})" if detail else "") + how_text
    line = "camera pose: not corrected, the surveyed pose kept"
    if angle is not None:
        line += f" (the frames aligned {angle:.2f} deg away{how_text})"
    warning = pose.get("warning")
    if warning and warning not in warnings:        # prepare's warnings are printed on their own
        line += f": {warning}"
    elif warning:
        line += "; the warning says why"
    return line


def _quantity(key: str, value: Any) -> str:
    """``residual_px: 0.31`` as ``residual 0.31 px`` (a list or table of numbers in turn)."""
    name, _, unit = key.rpartition("_") if key.rsplit("_", 1)[-1] in ("px", "deg", "m") else (key, "", "")
    return f"{name.replace('_', ' ')} {_numbers(value)}" + (f" {unit}" if unit else "")


def _numbers(value: Any) -> str:
    if isinstance(value, dict):
        return ", ".join(f"{k} {_numbers(v)}" for k, v in value.items())
    if isinstance(value, (list, tuple)):
        return ", ".join(_numbers(v) for v in value)
    return f"{value:.3g}" if isinstance(value, float) else str(value)


def estimates_figure(rows: list[dict], *, title: str = "", truth: list[dict] | None = None,
                     size_in: tuple[float, float] = (9, 8), font: float = 7) -> Figure:
    """The matplotlib figure of ``Pa``, ``Pd`` and ``Pd/Pa`` per channel over frames
    (statuses other than ok marked grey; ``truth`` frames dashed)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    frames = np.array([r["frame"] for r in rows])
    colours = ("tab:red", "tab:green", "tab:blue")
    fig, axes = plt.subplots(3, 1, figsize=size_in, sharex=True)
    for k, ch in enumerate("rgb"):
        pa = np.array([r[f"ambient_{ch}"] for r in rows], float)
        pd = np.array([r[f"direct_{ch}"] for r in rows], float)
        axes[0].plot(frames, pa, "-o", ms=3, color=colours[k], label=f"Pa {ch}")
        axes[1].plot(frames, pd, "-o", ms=3, color=colours[k], label=f"Pd {ch}")
        with np.errstate(divide="ignore", invalid="ignore"):
            axes[2].plot(frames, pd / pa, "-o", ms=3, color=colours[k], label=f"Pd/Pa {ch}")
        if truth:
            n = min(len(truth), len(rows))
            ta = np.array([t["ambient"][k] for t in truth[:n]])
            td = np.array([t["direct"][k] for t in truth[:n]])
            axes[0].plot(frames[:n], ta, "--", color=colours[k], alpha=0.6)
            axes[1].plot(frames[:n], td, "--", color=colours[k], alpha=0.6)
            axes[2].plot(frames[:n], td / ta, "--", color=colours[k], alpha=0.6)
    bad = [(r["frame"], r["status"]) for r in rows if r["status"] != "ok"]
    for ax in axes:
        for f, _ in bad:
            ax.axvline(f, color="0.8", lw=3, zorder=0)
    axes[0].set_ylabel("Pa (camera units)", fontsize=font + 1)
    axes[1].set_ylabel("Pd (camera units)", fontsize=font + 1)
    axes[2].set_ylabel("Pd / Pa", fontsize=font + 1)
    axes[2].set_xlabel("frame" + ("   (grey: status not ok)" if bad else "")
                       + ("   (dashed: truth)" if truth else ""), fontsize=font + 1)
    for ax in axes:
        ax.legend(fontsize=font, ncol=3, loc="upper right")
        ax.grid(alpha=0.3)
        ax.tick_params(labelsize=font)
    fig.suptitle(title or "light estimates", fontsize=font + 3)
    fig.tight_layout()
    return fig


def plot_estimates(rows: list[dict], path: Path, *, title: str = "", truth: list[dict] | None = None) -> None:
    """``Pa`` and ``Pd`` per channel over time (and ``Pd/Pa``) as a PNG (:func:`estimates_figure`)."""
    _save_figure(estimates_figure(rows, title=title, truth=truth), Path(path), dpi=100)


class EstimatesPlot:
    """The estimates figure rendered once to pixels; :meth:`image` marks a frame on it
    (a line drawn into a copy: no re-rendering while a sequence plays).

    Parameters
    ----------
    rows : list of dict
        ``estimates.csv`` rows (at least one).
    width, height : int
        Image size in pixels.
    """

    def __init__(self, rows: list[dict], *, title: str = "", width: int = 520, height: int = 440):
        import matplotlib.pyplot as plt

        fig = estimates_figure(rows, title=title, size_in=(width / 100, height / 100), font=6)
        fig.canvas.draw()
        self.background = np.asarray(fig.canvas.buffer_rgba())[..., :3].copy()
        h = self.background.shape[0]
        ax = fig.axes[0]
        lo, hi = ax.get_xlim()
        (x_lo, _), (x_hi, _) = ax.transData.transform([(lo, 0.0), (hi, 0.0)])
        self._x = (lo, hi, x_lo, x_hi)
        self._spans = [(int(h - b.y1), int(h - b.y0)) for b in (a.get_window_extent() for a in fig.axes)]
        plt.close(fig)

    def image(self, frame: float | None = None) -> NDArray[np.uint8]:
        """(H, W, 3) uint8: the figure with a black line at ``frame`` (none when None)."""
        img = self.background.copy()
        if frame is None:
            return img
        lo, hi, x_lo, x_hi = self._x
        if hi > lo:
            x = int(round(x_lo + (frame - lo) / (hi - lo) * (x_hi - x_lo)))
            if 0 <= x < img.shape[1]:
                for top, bottom in self._spans:
                    img[max(top, 0):bottom, max(x - 1, 0):x + 1] = 0
        return img


SAMPLE_COLOURS = {SAMPLE_REJECTED: (170, 60, 210), SAMPLE_DIRECT: (40, 100, 255), SAMPLE_AMBIENT: (30, 200, 60)}


def draw_samples(image: NDArray[np.uint8], samples: Samples, *, scale: int = 1, radius: int = 1) -> NDArray[np.uint8]:
    """``image`` (H, W, 3) uint8 enlarged ``scale`` times (nearest) with the samples drawn
    on it as small squares: blue = direct sample (in sun), green = ambient sample (in
    shadow), purple = rejected.

    ``samples`` : :class:`sunlit.estimate.Samples` (flat pixel indices and kinds).
    """
    w = image.shape[1]
    out = np.repeat(np.repeat(image, scale, axis=0), scale, axis=1) if scale > 1 else image.copy()
    h = out.shape[0]
    rows, cols = np.divmod(np.asarray(samples.pixels), w)
    rows, cols = rows * scale + scale // 2, cols * scale + scale // 2
    w = out.shape[1]
    for kind, colour in SAMPLE_COLOURS.items():
        sel = samples.kind == kind
        r, c = rows[sel], cols[sel]
        for dy in range(-radius, radius + 1):
            for dx in range(-radius, radius + 1):
                out[np.clip(r + dy, 0, h - 1), np.clip(c + dx, 0, w - 1)] = colour
    return out
