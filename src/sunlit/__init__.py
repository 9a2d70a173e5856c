"""sunlit: keep an outdoor scene's lighting up to date from a camera.

Offline (:mod:`sunlit.prepare`) an HDR environment map and a 3D model of the
site give albedo, normal and sky-visibility maps; online every frame gives the
sun's and the sky's strength by least squares. See ``SPEC.md`` for the whole.
"""

__version__ = "0.1.0"
