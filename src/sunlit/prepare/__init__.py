"""Offline stage (SPEC §5): geometry maps, sun irradiance at capture, albedo by
inverse global illumination, and the light-transport cache.

Everything here depends only on geometry and the capture; it is computed
once and cached in ``SCENE/.sunlit/`` (invalidated by a hash of its inputs).

:func:`run_prepare` is a short sequence of named steps, each a function from
data to data, in the modules of this package:

- ``camera_pose``: ``[camera] refine_pose``, the camera turned to the first frame;
- ``views``: each view's pixel rays cast into the site;
- ``transport``: surface nodes, the hemisphere rays of every point set;
- ``capture``: the sun at capture and what it reaches; the capture's sky (``panorama``:
  the sun's disc replaced, radiance per sky bin);
- ``albedo``: albedo by inverse global illumination, the sun's strength measured on the way;
- ``maps``: both views' maps, the camera's albedo looked up in the panorama;
- ``checks``: input errors (exit 2) and warnings;
- ``cache``: the cache key, ``prepared.npz``, the EXR maps and ``prepare.json``;
- ``stage``: :func:`run_prepare` and :func:`prepare` (the cache around it, and the report).

References
----------
Andersen, M., Jensen, T. (2005). Estimating and Applying Dynamic Light Changes
to Environment Maps in Real-time for use in Image Based Lighting. Master
thesis, Aalborg University (ch. 5-6: albedo, sky visibility, shadow maps).
Yu, Y., Debevec, P., Malik, J., Hawkins, T. (1999). Inverse global
illumination. SIGGRAPH 99.
"""

from .albedo import MIN_SUN_COS
from .cache import (CACHE_FORMAT, MAP_NAMES, cache_is_current, cache_key, default_cache_dir, load_prepared,
                    save_prepared, write_maps)
from .camera_pose import MAX_POSE_CORRECTION_DEG, camera_of
from .checks import MIN_CAMERA_SEEN, scale_warnings
from .maps import resample_to_camera
from .panorama import replace_sun, sky_bin_radiance
from .prepared import Prepared, ViewMaps
from .stage import adopt, prepare, run_prepare

__all__ = [
    "CACHE_FORMAT", "MAP_NAMES", "MAX_POSE_CORRECTION_DEG", "MIN_CAMERA_SEEN", "MIN_SUN_COS",
    "Prepared", "ViewMaps",
    "adopt", "cache_is_current", "cache_key", "camera_of", "default_cache_dir", "load_prepared", "prepare",
    "replace_sun", "resample_to_camera", "run_prepare", "save_prepared", "scale_warnings", "sky_bin_radiance",
    "write_maps",
]
