"""The panorama checked against the model before anything is derived from it (SPEC §12).

A panorama's *skyline* (where its pixels stop seeing sky and start seeing the
site) is fixed by the model and ``[envmap] position`` alone: it does not depend
on the light, the albedo or the sun. In the image it is a step of colour and
brightness (blue sky against brick, a white cloud against a dark roof) that
the site's texture and shadows do not line up with. So the model's skyline is
cast once, and every way the image could be wrong is scored by how strong the
image's steps are *on* it:

- as given, at every heading (one FFT of the column roll);
- mirrored left-right (the inside/outside-of-the-sphere mistake), upside
  down, and both;
- from capture points around ``[envmap] position``.

The score of a candidate is the mean rank (0..1 over all of the image's
neighbour steps) of the steps that the candidate's skyline crosses: 0.5 for an
image that has nothing to do with the model, about 0.85-0.95 for a correct one.
A panorama that fits better mirrored, upside down, turned to another heading
than the one stated, or from another position, or that fits at no heading at
all (transposed, re-shaped, another site's) is an input error naming
``[envmap] image``, ``heading_deg`` or ``position`` with the scores.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from ..conventions import equirect_directions
from ..geometry import RayCaster
from ..scene import Scene
from ..validate import InputError
from .checks import require_sky
from .views import view_hits

FLIPS = {"mirrored left-right": (slice(None), slice(None, None, -1)),
         "upside down": (slice(None, None, -1), slice(None)),
         "turned 180 deg (mirrored and upside down)": (slice(None, None, -1), slice(None, None, -1))}
MIN_LEAD = 0.12            # a skyline fit whose best heading leads the median heading by less than this is none
BETTER_BY = 0.05           # another reading of the image that fits better by this is the image's reading
HEADING_WORSE_BY = 0.12    # the stated heading's fit this far below the best heading's: the heading is wrong
POSITION_STEPS_M = (-4.0, -2.0, 0.0, 2.0, 4.0)   # capture points tried around [envmap] position: east, north ...
HEIGHT_STEPS_M = (-1.0, 0.0, 1.0)                # ... and up, then refined by halving steps down to:
FINEST_STEP_M = 0.25
GOOD_LEAD = 0.25           # a capture point elsewhere is named only where its skyline fits this well
WORKING_HEIGHT = 256       # larger panoramas are checked at this height (the skyline needs no more)
SEARCH_HEIGHT = 128        # the capture point is searched for at this height ...
SEARCH_STARTS = 3          # ... from the given point and the grid's best few
LOG_FLOOR = 1e-6


@dataclass
class SkylineFit:
    """How the panorama's image steps line up with the model's skyline.

    Attributes
    ----------
    scores : (W,) float64
        Score of each heading (column roll), index k = heading ``k * 360 / W`` degrees.
    best_deg : float
        The best heading, degrees clockwise from north.
    best : float
        Its score.
    lead : float
        The best score less the median over headings (how much the skyline singles out one heading).
    """

    scores: NDArray[np.float64]
    best_deg: float
    best: float
    lead: float

    def at(self, heading_deg: float) -> float:
        """The score at ``heading_deg`` (nearest column)."""
        w = len(self.scores)
        return float(self.scores[int(round(heading_deg * w / 360.0)) % w])


def model_skyline(caster: RayCaster, position: NDArray, height: int) -> NDArray[np.bool_]:
    """The panorama pixels that see sky from ``position`` at heading 0, (H, 2H) bool."""
    return ~view_hits(caster, position, equirect_directions(height, 0.0)).surface


def _rank01(x: NDArray) -> NDArray[np.float64]:
    order = np.argsort(x, kind="stable")
    ranks = np.empty(x.size, np.float64)
    ranks[order] = np.arange(x.size)
    return ranks / max(x.size - 1, 1)


def image_steps(radiance: NDArray) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """The rank (0..1) of each neighbour step of log colour: vertical (H-1, W) and horizontal (H, W, the
    last column's step wrapping round to the first)."""
    log = np.log(np.maximum(np.asarray(radiance, np.float32), LOG_FLOOR))
    down = np.linalg.norm(log[1:] - log[:-1], axis=-1)
    across = np.linalg.norm(np.roll(log, -1, axis=1) - log, axis=-1)
    ranks = _rank01(np.concatenate([down.ravel(), across.ravel()]))
    return ranks[:down.size].reshape(down.shape), ranks[down.size:].reshape(across.shape)


def _roll_correlation(image: NDArray, model: NDArray) -> NDArray[np.float64]:
    """``sum_rc image[r, c] * model[r, (c + k) % W]`` for every roll ``k``, (W,)."""
    w = image.shape[1]
    spectrum = np.conj(np.fft.rfft(image, axis=1)) * np.fft.rfft(model, axis=1)
    return np.fft.irfft(spectrum, n=w, axis=1).sum(axis=0)


def skyline_fit(steps: tuple[NDArray, NDArray], sky: NDArray[np.bool_]) -> SkylineFit:
    """The score of every heading: the mean step rank on the skyline ``sky`` (heading 0) rolled to it.

    The image's column ``c`` looks along the model's column ``c + k`` at heading ``k * 360 / W``
    (:func:`sunlit.conventions.equirect_angles`), so a heading is a roll of the model's skyline.
    """
    down, across = steps
    edge_down = (sky[1:] != sky[:-1]).astype(np.float64)
    edge_across = (np.roll(sky, -1, axis=1) != sky).astype(np.float64)
    count = edge_down.sum() + edge_across.sum()
    if count == 0:
        return SkylineFit(np.full(sky.shape[1], 0.5), 0.0, 0.5, 0.0)
    scores = (_roll_correlation(down, edge_down) + _roll_correlation(across, edge_across)) / count
    k = int(np.argmax(scores))
    best_deg = float((k * 360.0 / len(scores) + 180.0) % 360.0 - 180.0)
    return SkylineFit(scores, best_deg, float(scores[k]), float(scores[k] - np.median(scores)))


def check_panorama(scene: Scene, caster: RayCaster) -> dict[str, Any]:
    """Check the panorama against the model (see the module's text); its record (``prepare.json``'s
    ``panorama_check``).

    Raises
    ------
    InputError
        The image fits the model mirrored, upside down or at no heading (``envmap.image``), at another
        heading than the stated one (``envmap.heading_deg``), or from elsewhere (``envmap.position``).
    """
    env = scene.envmap
    radiance = _at_most(env.radiance, WORKING_HEIGHT)
    height = radiance.shape[0]
    steps = image_steps(radiance)
    sky = model_skyline(caster, env.position, height)
    require_sky(scene, sky)          # a capture point inside the geometry has no skyline to check
    given = skyline_fit(steps, sky)
    record: dict[str, Any] = {"skyline_score": given.best, "skyline_lead": given.lead,
                              "skyline_heading_deg": given.best_deg,
                              "skyline_heading_uncertainty_deg": 90.0 / sky.shape[1]}   # half a column
    image = f"[envmap] image {scene.raw['envmap']['image']}"
    for name, flip in FLIPS.items():
        other = skyline_fit(image_steps(radiance[flip]), sky)
        record[f"skyline_score_{name.split()[0]}"] = other.best
        if other.best > given.best + BETTER_BY and other.lead > given.lead:
            raise InputError(scene.file, "envmap.image", f"{image} looks {name}: the model's skyline "
                             f"lies on its edges {name} (score {other.best:.2f}) and not as given "
                             f"({given.best:.2f}; 0.5 is no fit): export the panorama again as an "
                             "equirectangular image seen from inside, zenith at the top, east to the right of "
                             "north")
    moved = _best_position(env.position, caster, radiance, steps, given)
    record["skyline_score_best_position"] = moved.best
    if moved.best > given.best + BETTER_BY and moved.lead >= GOOD_LEAD:
        raise InputError(scene.file, "envmap.position", f"the panorama's skyline fits the model better seen "
                         f"from about {np.round(moved.position, 2).tolist()} (score {moved.best:.2f}) than from "
                         f"[envmap] position {np.round(env.position, 2).tolist()} ({given.best:.2f}): check the "
                         "capture point (ENU metres, the lens's height above the ground included)")
    if given.lead < MIN_LEAD:
        raise InputError(scene.file, "envmap.image", f"{image} does not match the model at any heading: the "
                         f"model's skyline seen from [envmap] position lies on none of its edges (best score "
                         f"{given.best:.2f} at {given.best_deg:.1f} deg, {given.lead:.2f} above the median "
                         "heading's; a matching panorama leads by 0.3 or more): check that it is an "
                         "equirectangular (2:1) panorama of this site, not transposed or re-shaped, and "
                         "[envmap] position")
    if not env.heading_auto:
        stated = given.at(env.heading_deg)
        record["skyline_score_stated_heading"] = stated
        if stated < given.best - HEADING_WORSE_BY:
            default = "heading_deg" not in scene.raw["envmap"]
            said = "unset (0, north)" if default else f"{env.heading_deg:g} deg"
            raise InputError(scene.file, "envmap.heading_deg", f"the panorama's skyline fits the model at "
                             f"heading {given.best_deg:.1f} deg (score {given.best:.2f}), not at the heading "
                             f"given, {said} (score {stated:.2f}): set heading_deg = {given.best_deg:.1f} "
                             '(the azimuth of its centre column), or "auto"')
    return record


@dataclass
class _Moved:
    position: NDArray[np.float64]
    best: float
    lead: float


def _at_most(radiance: NDArray, rows: int) -> NDArray[np.float32]:
    """The panorama at ``rows`` rows at most (area-averaged)."""
    import cv2

    image = np.asarray(radiance, np.float32)
    if image.shape[0] <= rows:
        return image
    return cv2.resize(image, (2 * rows, rows), interpolation=cv2.INTER_AREA)


def _best_position(start: NDArray, caster: RayCaster, radiance: NDArray, steps: tuple[NDArray, NDArray],
                   given: SkylineFit) -> _Moved:
    """The capture point around ``start`` whose skyline fits the image best: a grid of
    :data:`POSITION_STEPS_M` at :data:`SEARCH_HEIGHT` rows at most, then a search along the axes with halving
    steps from the given point and the grid's best few; scored on ``radiance``'s ``steps`` (the image at
    its working height)."""
    image = _at_most(radiance, SEARCH_HEIGHT)
    small, rows = image_steps(image), image.shape[0]

    def fit_at(point: NDArray) -> _Moved:
        fit = skyline_fit(small, model_skyline(caster, point, rows))
        return _Moved(point, fit.best, fit.lead)

    grid = [fit_at(start)]
    for dx in POSITION_STEPS_M:
        for dy in POSITION_STEPS_M:
            for dz in HEIGHT_STEPS_M:
                point = start + np.array([dx, dy, dz])
                if (dx or dy or dz) and point[2] > 0.0:
                    grid.append(fit_at(point))
    starts = [grid[0]] + sorted(grid[1:], key=lambda m: -m.best)[:SEARCH_STARTS]
    out = max((_axis_search(m, fit_at) for m in starts), key=lambda m: m.best)
    if out.position is start:
        return _Moved(start, given.best, given.lead)
    full = skyline_fit(steps, model_skyline(caster, out.position, radiance.shape[0]))
    return _Moved(out.position, full.best, full.lead)


def _axis_search(out: _Moved, fit_at) -> _Moved:
    """``out`` moved along the axes while its fit improves, the step halved from 1 m to
    :data:`FINEST_STEP_M`."""
    step = 1.0
    while step >= FINEST_STEP_M:
        moved = False
        for axis in range(3):
            for sign in (-1.0, 1.0):
                point = out.position.copy()
                point[axis] += sign * step
                if point[2] > 0.0:
                    trial = fit_at(point)
                    if trial.best > out.best:
                        out, moved = trial, True
        if not moved:
            step /= 2.0
    return out
