"""Surface nodes over the site and the hemisphere rays of every point set (the light-transport cache)."""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from ..geometry import RayCaster
from ..io.meshes import Mesh
from ..progress import Steps
from ..transfer import LightTransport, NodeLayout, Nodes, build_nodes, gather
from .views import ViewHits

FALLBACK_SCALE_M = 10.0   # the site's scale (median depth) when neither view sees a surface


def surface_nodes(mesh: Mesh, env: ViewHits, cam: ViewHits, viewpoints: NDArray, *,
                  spacing_m: float | None, max_nodes: int, rng: np.random.Generator) -> Nodes:
    """Nodes over the site's surfaces, finer near the ``viewpoints`` (2, 3).

    The spacing is ``spacing_m`` or a sixtieth of the views' median depth, widened until there are at
    most ``max_nodes``.
    """
    depths = np.concatenate([cam.depth[cam.surface], env.depth[env.surface]])
    scale = float(np.median(depths)) if len(depths) else FALLBACK_SCALE_M
    spacing = spacing_m or scale / 60.0
    layout = NodeLayout(spacing, max(scale, 1.0), viewpoints)
    nodes = build_nodes(mesh, layout, rng=rng)
    while len(nodes) > max_nodes:
        spacing *= np.sqrt(len(nodes) / max_nodes) * 1.05
        layout = NodeLayout(spacing, max(scale, 1.0), viewpoints)
        nodes = build_nodes(mesh, layout, rng=rng)
    return nodes


def hemisphere_rays(caster: RayCaster, nodes: Nodes, env: ViewHits, cam: ViewHits, *, n_rays: int,
                    rng: np.random.Generator, steps: Steps) -> dict[str, LightTransport]:
    """The transfer of the panorama's, the camera's and the nodes' points, each timed as ``hemisphere rays: NAME``."""
    transfers: dict[str, LightTransport] = {}
    for name, points, normals in (("envmap", env.points, env.normals), ("camera", cam.points, cam.normals),
                                  ("nodes", nodes.position, nodes.normal)):
        with steps.step(f"hemisphere rays: {name}", total=len(points)) as advance:
            transfers[name] = gather(caster, points, normals, nodes, n_rays, rng, progress=advance)
    return transfers
