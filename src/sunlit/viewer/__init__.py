"""``sunlit view SCENE``: the web viewer (SPEC §8), a viser page served on localhost.

Everything it shows is computed by :mod:`sunlit.pipeline` (the same
:class:`~sunlit.pipeline.Runner` that ``sunlit run`` uses); this package only
lays out controls and pictures and turns the user's input into calls.
"""

from .app import Viewer, check_port, serve

__all__ = ["Viewer", "check_port", "serve"]
