"""Surface nodes over the site and the hemisphere rays of every point set (the light-transport cache)."""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp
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
                    rng: np.random.Generator, steps: Steps) -> tuple[Nodes, dict[str, LightTransport]]:
    """The transfer of the panorama's, the camera's and the nodes' points, each timed as ``hemisphere rays: NAME``,
    and the nodes that light can take to the views.

    A node is kept when a pixel of either view lies on it, when a ray from a view's point ends on it, or
    when a ray from such a node does (two bounces from the views); only the kept nodes cast rays. The
    rest (the underside of a ground plane, ground far behind every wall) can send a view light only
    after three bounces: a ray that ends on one counts as lost. On the courtyard this keeps half of the
    nodes.
    """
    transfers: dict[str, LightTransport] = {}
    for name, view in (("envmap", env), ("camera", cam)):
        with steps.step(f"hemisphere rays: {name}", total=len(view.points)) as advance:
            transfers[name] = gather(caster, view.points, view.normals, nodes, n_rays, rng, progress=advance)
    reached = _ends_on(transfers.values(), len(nodes))
    for view in (env, cam):
        own = nodes.locate(view.points, view.normals)
        reached[own[own >= 0]] = True
    first = np.flatnonzero(reached)
    with steps.step("hemisphere rays: nodes", total=len(first)) as advance:
        near = gather(caster, nodes.position[first], nodes.normal[first], nodes, n_rays, rng, progress=advance)
        second = np.flatnonzero(_ends_on([near], len(nodes)) & ~reached)
        far = gather(caster, nodes.position[second], nodes.normal[second], nodes, n_rays, rng)
    rows = np.concatenate([first, second])
    order = np.argsort(rows)
    keep = np.zeros(len(nodes), bool)
    keep[rows] = True
    transfers["nodes"] = LightTransport(sp.vstack([near.sky, far.sky], format="csr")[order],
                                        sp.vstack([near.hits, far.hits], format="csr")[order],
                                        np.concatenate([near.lost, far.lost])[order], n_rays)
    kept = Nodes(nodes.layout, nodes.keys[keep], nodes.position[keep], nodes.normal[keep], nodes.area[keep])
    return kept, {name: _keep_columns(t, keep) for name, t in transfers.items()}


def _ends_on(transfers, n_nodes: int) -> NDArray[np.bool_]:
    """(K,) bool: the nodes a ray of any of ``transfers`` ends on."""
    out = np.zeros(n_nodes, bool)
    for t in transfers:
        out[t.hits.indices] = True
    return out


def _keep_columns(t: LightTransport, keep: NDArray[np.bool_]) -> LightTransport:
    """``t`` over the kept nodes only; rays that ended on another node are lost."""
    dropped = np.asarray(t.hits[:, ~keep].sum(axis=1), dtype=np.float32).ravel()
    return LightTransport(t.sky, t.hits[:, keep].tocsr(), t.lost + dropped, t.rays)
