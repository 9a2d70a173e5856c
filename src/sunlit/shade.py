"""Virtual objects: shading, shadows and compositing into the camera's frames (SPEC §7.3-7.5).

An object pixel's linear value is

    albedo_d/pi * ( E_a(x)*Pa + E_d(x)*Pd + Pd * max(0, n.l) * V(x) ) + L_spec(x)

averaged over the pixel's samples (:mod:`sunlit.object_samples`: 4x4 of them where the outline, a crease,
an overlap or the objects' own shadow edge crosses the pixel), with ``E_a``, ``E_d`` the irradiance per
unit Pa and Pd that the sample's gather rays bring through the scene's own transfer
(:mod:`sunlit.object_light`), ``V`` exact sun visibility against the scene and every object, and, for
glossy objects, ``L_spec`` their GGX reflection of the same transfer and of the sun. Real geometry in
front of an object hides it (the camera rays are cast against scene and objects together).

A background pixel keeps its texture and is scaled per channel by the ratio
rule of SPEC §7.4, extended with what the objects reflect back:

    ((w + b_a - o_a + r_a)*Pa + (s'*n.l + b_d - o_d + r_d)*Pd) / ((w + b_a)*Pa + (s*n.l + b_d)*Pd)

``s'`` is its sun visibility with the objects present; ``o_a``, ``o_d`` the
light (sky, ground and bounce, per unit Pa and Pd) that its hemisphere rays
no longer receive because an object is in the way; ``r_a``, ``r_d`` the light
those objects send back instead. Everything here is fixed per sun position
except one sparse product per frame; pixels the objects do not touch keep
their input code values exactly.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np
import scipy.sparse as sp
from numpy.typing import NDArray
from scipy.spatial.transform import Rotation

from .conventions import Camera, project
from .geometry import RayCaster
from .io.images import ToneCurve, encode_levels
from .io.meshes import Mesh
from .lighting import LinearLight, SunState
from .linalg import matmul
from .object_light import (
    SMOOTH_RADIUS,
    GlossySamples,
    ObjectLight,
    ObjectSurfaces,
    back_light,
    contact_rays,
    contact_smoothing,
    fold_back,
    gather_rays,
    light_sets,
    material,
    smoothing_matrix,
)
from .object_samples import (
    ObjectSamples,
    cast_pixels,
    object_samples,
    subpixel_points,
    sun_term,
    supersampled_sun,
)
from .prepare import ViewMaps
from .probes import Probes
from .tolerances import tol
from .transfer import Nodes

CONTACT_REACH = 1.5         # contact occlusion is cast for points within this many object radii
CONTACT_GRAZING_COS = 0.25  # a pixel's footprint on a surface seen at a grazing angle: at most 4x its depth/fx
PRUNE_EFFECT = 1e-3         # background pixels the objects change by less than this keep their input values
MIN_PA_FAST = 1e-6          # a frame whose Pa is above this in every channel divides by ~0 only on dark pixels


def rotation_matrix(rotation_deg: NDArray) -> NDArray[np.float64]:
    """``R = Rz @ Ry @ Rx`` for rotations in degrees about the world x, y, z axes (SPEC §4)."""
    ax, ay, az = np.radians(np.asarray(rotation_deg, dtype=np.float64))
    cx, sx, cy, sy, cz, sz = np.cos(ax), np.sin(ax), np.cos(ay), np.sin(ay), np.cos(az), np.sin(az)
    rx = np.array([[1, 0, 0], [0, cx, -sx], [0, sx, cx]])
    ry = np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
    rz = np.array([[cz, -sz, 0], [sz, cz, 0], [0, 0, 1]])
    return rz @ ry @ rx


def rotation_degrees(matrix: NDArray) -> NDArray[np.float64]:
    """The ``rotation_deg`` (about world x, y, z) whose :func:`rotation_matrix` is ``matrix`` (3, 3)."""
    return Rotation.from_matrix(np.asarray(matrix, dtype=np.float64)).as_euler("xyz", degrees=True)


@dataclass
class PlacedObjects:
    """Every ``[[objects]]`` mesh in world coordinates, as one triangle set.

    Attributes
    ----------
    mesh : Mesh
        World vertices and faces of all objects.
    vertex_normals : (V, 3) float64
        Smooth shading normals (sharp where faces have their own vertices).
    face_albedo : (F, 3) float32
        The mesh's material where it has one, else the bundle's ``albedo`` (else 0.7 grey).
    object_of_face : (F,) int64
    bounds : (2, 3) float64
        Axis-aligned box of all objects.
    face_roughness, face_metallic : (F,) float64
        glTF metallic-roughness per face; roughness NaN where the object is Lambertian.
    """

    mesh: Mesh
    vertex_normals: NDArray[np.float64]
    face_albedo: NDArray[np.float32]
    object_of_face: NDArray[np.int64]
    bounds: NDArray[np.float64]
    per_object_bounds: list[NDArray[np.float64]] = field(default_factory=list)
    face_roughness: NDArray[np.float64] | None = None
    face_metallic: NDArray[np.float64] | None = None

    @property
    def centre(self) -> NDArray[np.float64]:
        return self.bounds.mean(axis=0)

    @property
    def radius(self) -> float:
        return float(np.linalg.norm(self.bounds[1] - self.bounds[0]) / 2.0)


DEFAULT_ALBEDO = (0.7, 0.7, 0.7)


def place_objects(objects: list, overrides: dict[int, dict] | None = None) -> PlacedObjects | None:
    """Scale, rotate (``R = Rz Ry Rx``) and move each object to its position; None without objects.

    ``overrides`` maps an object's index to replacement ``position``,
    ``rotation_deg`` or ``scale`` (the viewer's gizmo).
    """
    if not objects:
        return None
    verts, faces, albedo, owner, normals, boxes = [], [], [], [], [], []
    off = 0
    for i, obj in enumerate(objects):
        o = dict(position=obj.position, rotation_deg=obj.rotation_deg, scale=obj.scale)
        o.update((overrides or {}).get(i, {}))
        rot = rotation_matrix(o["rotation_deg"])
        v = (float(o["scale"]) * obj.mesh.vertices) @ rot.T + np.asarray(o["position"], dtype=np.float64)
        m = Mesh(v, obj.mesh.faces)
        verts.append(v)
        faces.append(obj.mesh.faces + off)
        normals.append(m.vertex_normals())
        fallback = np.asarray(obj.albedo if obj.albedo is not None else DEFAULT_ALBEDO, np.float32)
        a = np.broadcast_to(fallback, (len(obj.mesh.faces), 3)).copy()
        if obj.mesh.face_albedo is not None:
            fa = obj.mesh.face_albedo
            a = np.where(np.isfinite(fa), fa, a).astype(np.float32)
        albedo.append(a)
        owner.append(np.full(len(obj.mesh.faces), i, np.int64))
        boxes.append(np.stack([v.min(axis=0), v.max(axis=0)]))
        off += len(v)
    v = np.concatenate(verts)
    owner_of = np.concatenate(owner)
    rough = np.array([np.nan if getattr(o, "roughness", None) is None else o.roughness for o in objects])[owner_of]
    metal = np.array([getattr(o, "metallic", 0.0) for o in objects], np.float64)[owner_of]
    return PlacedObjects(Mesh(v, np.concatenate(faces)), np.concatenate(normals), np.concatenate(albedo),
                         owner_of, np.stack([v.min(axis=0), v.max(axis=0)]), boxes, rough, metal)


def face_material(placed: PlacedObjects) -> tuple[NDArray, NDArray, NDArray]:
    """The metallic-roughness material of every object triangle: diffuse albedo, ``F0``, GGX alpha
    (:func:`sunlit.object_light.material`)."""
    n = len(placed.mesh.faces)
    rough = placed.face_roughness if placed.face_roughness is not None else np.full(n, np.nan)
    metal = placed.face_metallic if placed.face_metallic is not None else np.zeros(n)
    return material(np.asarray(placed.face_albedo, np.float64), rough, metal)


def combined_caster(vertices: NDArray, faces: NDArray, placed: PlacedObjects) -> RayCaster:
    """One ray caster over the scene (``vertices``, ``faces``: its triangles first) and the placed objects."""
    return RayCaster(np.concatenate([vertices, placed.mesh.vertices]),
                     np.concatenate([faces, placed.mesh.faces + len(vertices)]))


def placement_warnings(placed: PlacedObjects, scene_caster: RayCaster, probe_bounds: NDArray | None) -> list[str]:
    """Warnings for objects outside the probe region or cutting through the scene geometry."""
    out = []
    for i, box in enumerate(placed.per_object_bounds):
        if probe_bounds is not None:
            lo, hi = probe_bounds
            if np.any(box[0] < lo - 1e-6) or np.any(box[1] > hi + 1e-6):
                out.append(f"object {i} extends outside the probe region [probes] bounds "
                           f"{lo.tolist()}..{hi.tolist()}: its lighting there is extrapolated")
    # edges of the object's triangles, shortened by 1 cm at each end, that pass through scene triangles
    tri = placed.mesh.triangles
    a = tri.reshape(-1, 3)
    b = tri[:, [1, 2, 0]].reshape(-1, 3)
    v = b - a
    length = np.linalg.norm(v, axis=1)
    ok = length > 0.03
    d = v[ok] / length[ok, None]
    cut = scene_caster.occluded(a[ok] + 0.01 * d, d, length[ok] - 0.02)
    if cut.any():
        face = np.repeat(np.arange(len(tri)), 3)[ok][cut]
        for i in np.unique(placed.object_of_face[face]):
            out.append(f"object {i} intersects the scene geometry ({int(np.sum(placed.object_of_face[face] == i))} "
                       "edges pass through it): parts of it are hidden inside real surfaces")
    return out


def unseen_object_warnings(placed: PlacedObjects, camera: Camera, coverage: NDArray) -> list[str]:
    """Warnings for objects the camera cannot see: behind it, outside its view, or hidden by real
    geometry (underground, inside a building). ``coverage``: (H*W,) the compositor's object coverage."""
    out = []
    vertices = placed.mesh.vertices
    vertex_object = np.full(len(vertices), -1, np.int64)
    vertex_object[placed.mesh.faces.ravel()] = np.repeat(placed.object_of_face, 3)
    u, v, depth = project(camera, vertices)
    inside = (depth > 0) & (u >= 0) & (u < camera.width) & (v >= 0) & (v < camera.height)
    in_view = [bool(np.any(inside[vertex_object == i])) for i in range(len(placed.per_object_bounds))]
    for i, seen in enumerate(in_view):
        if not seen:
            where = "behind the camera" if np.all(depth[vertex_object == i] <= 0) else "outside the camera's view"
            out.append(f"object {i} is {where}: it will not appear in the composite; check [[objects]] position "
                       "(ENU metres) against [camera] position and look_at")
    if any(in_view) and not np.any(coverage > 0):
        out.append("the objects are in the camera's view but hidden by the scene geometry everywhere (below the "
                   "ground, inside a building?): check [[objects]] position")
    return out


# ---------------------------------------------------------------- the object's pixels


class ObjectShadow:
    """The objects' shadow on the scene's pixels: which sunlit pixels lose the sun, and how much of each.

    Parameters
    ----------
    camera : Camera
    objects, scene : RayCaster
        The objects alone (the shadow's casters) and the scene alone (the sub-pixel points).
    placed : PlacedObjects
    surface : (H*W,) bool
        The scene's surface pixels.
    position, normal : (H*W, 3)
        Their points and normals (NaN off the surface).
    """

    def __init__(self, camera: Camera, objects: RayCaster, scene: RayCaster, placed: PlacedObjects,
                 surface: NDArray, position: NDArray, normal: NDArray):
        self.camera, self.objects_caster, self.scene_caster, self.placed = camera, objects, scene, placed
        self.surface, self._pos, self._nrm = surface, position, normal
        # the surface pixels' offsets from the objects' centre, for the shadow candidates of a sun move
        self._rel = np.nan_to_num(position - placed.centre, nan=1e30)
        self._rel2 = np.einsum("ij,ij->i", self._rel, self._rel)

    def shadowed(self, sun_dir: NDArray, sun_visibility: NDArray) -> tuple[NDArray[np.int64], NDArray[np.float64]]:
        """The scene's sunlit pixels (flat indices) whose sun the objects take away (s -> s'), and the share
        of each pixel's area they take it from: 1 inside the shadow; on its edge (a pixel whose centre test
        differs from a neighbour's) the share of ``EDGE_SAMPLES^2`` sub-pixel points of the scene, found by
        the camera's own rays, that the objects hide from the sun (the box filter of the object's edges)."""
        surf_idx = np.flatnonzero(self.surface)
        cand = surf_idx[sun_visibility > tol.sunlit] if sun_dir[2] > 0 else np.zeros(0, np.int64)
        if len(cand):   # only points whose ray to the sun passes the objects' bounding sphere can lose it
            along = self._rel[cand] @ sun_dir
            r = self.placed.radius
            cand = cand[(self._rel2[cand] - along * along <= r * r) & (along <= r)]
        if not len(cand):
            return cand, np.zeros(0)
        org = self.objects_caster.offset(self._pos[cand], self._nrm[cand])
        shade = self.objects_caster.occluded(org, np.broadcast_to(sun_dir, (len(cand), 3)))
        h, w = self.camera.height, self.camera.width
        inside = np.zeros(h * w, np.uint8)
        inside[cand[shade]] = 1
        outside = np.zeros(h * w, np.uint8)
        outside[cand[~shade]] = 1
        k = np.ones((3, 3), np.uint8)
        near_out = cv2.dilate(outside.reshape(h, w), k).ravel() > 0
        near_in = cv2.dilate(inside.reshape(h, w), k).ravel() > 0
        edge = (shade & near_out[cand]) | (~shade & near_in[cand])
        share = shade.astype(np.float64)
        if edge.any():
            share[edge] = self._edge_share(cand[edge], sun_dir)
        keep = share > 0
        return cand[keep], share[keep]

    def _edge_share(self, pixels: NDArray[np.int64], sun_dir: NDArray) -> NDArray[np.float64]:
        """Per pixel, the share of its ``EDGE_SAMPLES^2`` sub-pixel scene points the objects hide from the sun
        (a point the scene itself shades, or the sky, counts as not hidden)."""
        u, v = subpixel_points(pixels, self.camera.width)
        hits = cast_pixels(self.camera, self.scene_caster, u, v)
        ok = hits.hits.hit
        pos = hits.origin + hits.direction[ok] * hits.hits.distance[ok, None]
        nrm = hits.hits.normal[ok].astype(np.float64)
        nrm[np.einsum("ij,ij->i", nrm, hits.direction[ok]) > 0] *= -1.0       # the side the camera sees
        hidden = np.zeros(len(u), bool)
        facing = nrm @ sun_dir > 0
        idx = np.flatnonzero(ok)[facing]
        hidden[idx] = self.objects_caster.occluded(self.objects_caster.offset(pos[facing], nrm[facing]),
                                                   np.broadcast_to(sun_dir, (len(idx), 3)))
        return hidden.reshape(len(pixels), -1).mean(axis=1)


class Compositor:
    """Shades the objects and their effect on the scene for one camera, frame after frame.

    Built once per object placement; :meth:`update_sun` on sun moves (with the
    pipeline's :class:`~sunlit.lighting.SunState`, after the probes took it);
    :meth:`composite` per frame.

    Parameters
    ----------
    camera : Camera
    view : ViewMaps
        The camera's prepared maps (the scene's surface pixels).
    nodes : Nodes
        The prepared surface nodes (where contact rays would have ended).
    scene_caster : RayCaster
    placed : PlacedObjects
    probes : Probes
        Their SH sets follow the sun (the pipeline updates them before this).
    capture_ratio : (3,) float
        The capture's ``Pd/Pa`` (:meth:`LightModel.capture_ratio`): the light at which a
        pixel's change is judged too small to touch.
    seed : int
    """

    def __init__(self, camera: Camera, view: ViewMaps, nodes: Nodes, scene_caster: RayCaster, placed: PlacedObjects,
                 probes: Probes, *, capture_ratio: NDArray, node_albedo: NDArray, seed: int = 0, grain: bool = False,
                 traced: dict | None = None):
        self.camera = camera
        # what the set-up traces (rays, their folds, the samples' smoothing): given (the objects' cache,
        # :mod:`sunlit.objects_cache`) or traced here and kept, by name
        self.traced = {} if traced is None else traced
        self.grain = grain
        self._grain_seed = seed + 7
        self._grain_rng = np.random.default_rng(self._grain_seed)     # the grain of frames given no index
        self.placed, self.probes, self.scene_caster = placed, probes, scene_caster
        self.n_scene_faces = scene_caster.n_faces
        self.prune_ratio = float(np.mean(capture_ratio))
        self.objects_caster = RayCaster(placed.mesh.vertices, placed.mesh.faces)
        self.combined = combined_caster(scene_caster.vertices, scene_caster.faces, placed)
        self.samples = object_samples(camera, self.combined, self.n_scene_faces, placed)
        self.face_material = face_material(placed)            # (diffuse, F0, alpha) per object triangle
        self.surfaces = ObjectSurfaces(placed.mesh.faces, len(placed.mesh.vertices), placed.face_albedo,
                                       self.face_material[0])
        self._shading(nodes, node_albedo, seed)
        # the scene's surface pixels near the objects get contact occlusion
        self.surface = np.isfinite(view.depth).ravel()
        self.surface_index = np.full(camera.width * camera.height, -1, np.int64)
        self.surface_index[self.surface] = np.arange(int(self.surface.sum()))
        pos = view.position.reshape(-1, 3)
        nrm = view.normal.reshape(-1, 3)
        near = self.surface & _near_box(pos, placed.bounds, CONTACT_REACH * placed.radius)
        self.contact_pixels = np.flatnonzero(near)
        self._contact = _kept(self.traced, "contact", lambda: contact_rays(
            self.combined, scene_caster, self.n_scene_faces, nodes, self.surfaces, pos[near], nrm[near], seed=seed + 1))
        self._nrm = nrm
        self._contact_back = _kept(self.traced, "contact_back", lambda: fold_back(self._contact, probes))
        footprint = view.depth.ravel()[near] / camera.fx / np.maximum(
            np.abs(np.einsum("ij,ij->i", nrm[near], _view_dirs(camera, pos[near]))), CONTACT_GRAZING_COS)
        self._contact_smooth = contact_smoothing(self._contact, pos[near], nrm[near], footprint)
        self.shadow = ObjectShadow(camera, self.objects_caster, scene_caster, placed, self.surface, pos, nrm)
        self.sun_dir: NDArray | None = None

    def _shading(self, nodes: Nodes, node_albedo: NDArray, seed: int) -> None:
        """Per object sample, its gather rays through the scene's transfer (:mod:`sunlit.object_light`);
        the samples' weights into their pixels."""
        s, placed = self.samples, self.placed
        self._diffuse, f0, alpha = (m[s.triangle] for m in self.face_material)
        light_args = dict(node_albedo=node_albedo, objects=self.objects_caster, scene=self.scene_caster,
                          centre=placed.centre, radius=placed.radius)
        g = np.flatnonzero(np.isfinite(alpha))
        views = self.camera.position - s.position[g]
        views /= np.linalg.norm(views, axis=1, keepdims=True)
        self.glossy = GlossySamples.build(g, s.position[g], s.normal[g], views, f0[g], alpha[g], s.geometric[g],
                                          combined=self.combined, n_scene_faces=self.n_scene_faces, nodes=nodes,
                                          objects=self.surfaces, probes=self.probes, light_args=light_args,
                                          seed=seed + 2, traced=_kept(self.traced, "glossy", dict))
        kept = self.traced
        self._gather = rays = _kept(kept, "gather", lambda: gather_rays(
            self.combined, self.n_scene_faces, nodes, self.surfaces, s.position, s.normal, seed=seed,
            geometric=s.geometric))
        self._gather_back = _kept(kept, "gather_back", lambda: fold_back(rays, self.probes))
        self.light = ObjectLight(rays, _kept(kept, "smooth", lambda: smoothing_matrix(
            s.position, s.normal, SMOOTH_RADIUS * placed.radius)), **light_args)
        self.object_pixels = s.pixels
        local = np.searchsorted(s.pixels, s.pixel)
        self.sample_to_pixel = sp.csr_matrix((s.weight / np.pi, (local, np.arange(len(s.pixel)))),
                                             shape=(len(s.pixels), len(s.pixel)))
        self.coverage = s.coverage[s.pixels]

    # ---------------------------------------------------------- per sun position

    def update_sun(self, sun: SunState) -> None:
        """Sun-dependent parts: the objects' sun term, shadows and occlusion on the scene."""
        sun_dir = sun.sun_dir
        terms = sun.camera
        object_direct = self._object_sun(sun_dir)
        # what every set of rays needs this sun move, once: the objects' vertices' sun visibility, the probe
        # and node light sets side by side
        self._vertex_sun = (sun_term(self.combined, self.placed.mesh.vertices, self.placed.vertex_normals, sun_dir)
                            > 0).astype(np.float64)
        self._probe_sets = light_sets(self.probes.sh).astype(np.float32)
        node_sets = light_sets(sun.nodes)
        irr = self.light.irradiance(sun, LinearLight(*back_light(self._gather, self._gather_back, self._probe_sets,
                                                                  sun, self._vertex_sun)), node_sets)
        albedo = self._diffuse
        self.object_light = LinearLight(np.asarray(self.sample_to_pixel @ (albedo * irr.ambient)),
                                        np.asarray(self.sample_to_pixel @ (albedo * irr.direct)) + object_direct)
        if self.glossy is not None:
            g = self.glossy
            spec = g.radiance(sun, self._probe_sets, node_sets, self._vertex_sun,
                              sun_term(self.combined, g.position, g.normal, sun_dir) > 0)
            to_pixel = np.pi * self.sample_to_pixel[:, g.index]      # sample_to_pixel holds albedo's 1/pi
            self.object_light = LinearLight(self.object_light.ambient + to_pixel @ spec.ambient,
                                            self.object_light.direct + to_pixel @ spec.direct)
        shadowed, blocked = self.shadow.shadowed(sun_dir, terms.sun_visibility)
        # the sun a shadowed pixel loses: its share blocked (sub-pixel at the shadow's edge) x s x n.l
        ndl_bg = blocked * terms.sun_visibility[self.surface_index[shadowed]] * \
            np.maximum(self._nrm[shadowed] @ sun_dir, 0.0)
        (back_a, back_d), (lost_a, lost_d) = self._contact_light(sun, node_sets)
        # per affected pixel: numerator coefficients (ambient', direct') and denominator (ambient, direct)
        affected = _union(shadowed, self.contact_pixels, len(self.surface))
        amb = np.zeros((len(affected), 3))
        dirc = np.zeros((len(affected), 3))
        k = self.surface_index[affected]
        amb0 = terms.ambient[k].astype(np.float64)
        dir0 = terms.direct[k].astype(np.float64)
        amb[:] = amb0
        dirc[:] = dir0
        pos_s = np.searchsorted(affected, shadowed)
        dirc[pos_s] -= ndl_bg[:, None]
        pos_c = np.searchsorted(affected, self.contact_pixels)
        amb[pos_c] += back_a - lost_a
        dirc[pos_c] += back_d - lost_d
        amb, dirc = np.maximum(amb, 0.0), np.maximum(dirc, 0.0)
        # pixels whose light changes by less than 0.1 % (at the capture's sun-to-sky ratio) keep their values
        ref = self.prune_ratio
        with np.errstate(divide="ignore", invalid="ignore"):
            effect = np.abs((amb + ref * dirc) / (amb0 + ref * dir0) - 1.0).max(axis=1)
        keep = ~(effect <= PRUNE_EFFECT)
        self.affected = affected[keep]
        self.object_light = LinearLight(self.object_light.ambient.astype(np.float32),
                                        self.object_light.direct.astype(np.float32))
        self.touched = _union(self.affected, self.object_pixels, len(self.surface))
        self._io = np.searchsorted(self.touched, self.object_pixels)
        self.num, self.den, self._dark = _ratio_terms(np.searchsorted(self.touched, self.affected), len(self.touched),
                                                      (amb[keep], dirc[keep]), (amb0[keep], dir0[keep]))
        self.sun_dir = sun_dir

    def _object_sun(self, sun_dir: NDArray) -> NDArray[np.float64]:
        """The objects' pixels' sun term per unit Pd: albedo x n.l x exact visibility against scene and
        objects, averaged over each pixel's samples; where the objects' own shadow edge crosses a pixel
        of one sample (its visibility differs from a neighbour's), over ``EDGE_SAMPLES^2`` of them."""
        s = self.samples
        vis = sun_term(self.combined, s.position, s.normal, sun_dir)
        out = np.asarray(self.sample_to_pixel @ (vis[:, None] * self._diffuse))
        h, w = self.camera.height, self.camera.width
        whole = s.weight >= 1.0                                    # interior pixels: one sample, covered
        single = np.searchsorted(s.pixels, s.pixel[whole])
        if not len(single) or sun_dir[2] <= 0:
            return out
        centre = np.full(h * w, np.nan)
        at = np.zeros(len(s.pixels))
        np.add.at(at, np.searchsorted(s.pixels, s.pixel), (vis > 0).astype(float) * s.weight)
        centre[s.pixels] = at
        grid = centre.reshape(h, w)
        lo = cv2.erode(np.nan_to_num(grid, nan=1.0).astype(np.float32), np.ones((3, 3), np.uint8))
        hi = cv2.dilate(np.nan_to_num(grid, nan=0.0).astype(np.float32), np.ones((3, 3), np.uint8))
        pix = s.pixels[single]
        edge = single[(lo.ravel()[pix] < hi.ravel()[pix])]
        if len(edge):
            out[edge] = supersampled_sun(self.camera, self.combined, self.n_scene_faces, self.placed, s.pixels[edge],
                                         sun_dir, self.surfaces.diffuse)
        return out

    def _contact_light(self, sun: SunState, node_sets: NDArray) -> tuple[tuple[NDArray, NDArray],
                                                                          tuple[NDArray, NDArray]]:
        """Per contact pixel, per unit Pa and Pd: the light the objects send back, and the light
        (sky, ground, bounce) they block: ``((back_a, back_d), (lost_a, lost_d))``, each (N, 3);
        ``node_sets``: the nodes' radiance as :func:`~sunlit.object_light.light_sets`."""
        c = self._contact
        ground = sun.ground
        nodes_ad = matmul(c.nodes, node_sets)
        lost_a = np.pi * (c.sky @ sun.sky + nodes_ad[:, :3] + c.ground[:, None] * ground.ambient[None, :])
        lost_d = np.pi * (nodes_ad[:, 3:] + c.ground[:, None] * ground.direct[None, :])
        back_a, back_d = back_light(c, self._contact_back, self._probe_sets, sun, self._vertex_sun)
        smooth = self._contact_smooth
        return (smooth @ back_a, smooth @ back_d), (smooth @ lost_a, smooth @ lost_d)

    # ---------------------------------------------------------- per frame

    def _light_parts(self, ambient: NDArray, direct: NDArray) -> tuple[NDArray, NDArray]:
        """Per touched pixel the ratio-rule scale, and per object pixel the objects' light, premultiplied
        by their coverage (linear): what the light alone gives, without the plate."""
        pa, pd = np.asarray(ambient, np.float32), np.asarray(direct, np.float32)
        with np.errstate(divide="ignore", invalid="ignore"):
            scale = self.num.at(pa, pd)
            scale /= self.den.at(pa, pd)
            # with Pa > MIN_PA_FAST and finite light, den > tiny off the dark rows (their ambient part is
            # > tiny / MIN_PA_FAST): the old rule, den <= tiny -> a ratio of 1, is needed only on those
            fast = pa.min() > MIN_PA_FAST and np.isfinite(pa).all() and np.isfinite(pd).all() and pd.min() >= 0
            d = self._dark if fast else slice(None)
            num, den = (LinearLight(t.ambient[d], t.direct[d]).at(pa, pd) for t in (self.num, self.den))
            scale[d] = np.where(den > tol.tiny, num / den, 1.0)
        return scale, self.object_light.at(pa, pd)

    def _frame_parts(self, codes: NDArray, ambient: NDArray, direct: NDArray,
                     tone_curve: ToneCurve) -> tuple[NDArray, NDArray, NDArray]:
        """Per touched pixel, the plate's linear value and its ratio-rule scale, and per object pixel the
        objects' light, premultiplied by their coverage (linear)."""
        scale, obj = self._light_parts(ambient, direct)
        return _linear(codes.reshape(-1, 3)[self.touched], tone_curve), scale, obj

    def composite(self, codes: NDArray, ambient: NDArray, direct: NDArray, tone_curve: ToneCurve, *,
                  frame_index: int | None = None) -> NDArray:
        """The frame's code values (H, W, 3) in [0, 1] with the objects in; untouched pixels unchanged:
        ``plate * shadow * (1 - a) + object`` in linear light (:meth:`layers`), encoded. A frame of uint8
        levels gives uint8 levels (rounded). ``frame_index``: the frame's number, whose own stream then
        draws its grain (the same frame, the same grain, whatever ran before it)."""
        h, w = self.camera.height, self.camera.width
        out = codes.reshape(-1, 3).copy()
        bg, scale, obj = self._frame_parts(codes, ambient, direct, tone_curve)
        io = self._io
        bg *= scale
        bg[io] = bg[io] * (1.0 - self.coverage[:, None]) + obj
        out[self.touched] = self._encoded(bg, io, self.coverage, codes, out.dtype, tone_curve, frame_index)
        return out.reshape(h, w, 3)

    def composite_moved(self, codes: NDArray, ambient: NDArray, direct: NDArray, tone_curve: ToneCurve,
                        move, box: tuple[slice, slice], *, frame_index: int | None = None) -> NDArray:
        """:meth:`composite` of a frame whose content is this compositor's view moved (a shaken camera,
        ``[camera] stabilize``): the layers are made in this view over ``box`` (which holds every touched
        pixel), ``move`` takes each (bh, bw, C) layer to the frame's view, and the frame's own pixels are
        blended under them. The plate is never resampled: its texture stays as sharp as the frame's."""
        h, w = self.camera.height, self.camera.width
        (r0, r1), (c0, c1) = (box[0].start, box[0].stop), (box[1].start, box[1].stop)
        bw = c1 - c0
        local = self._box_index(box)                         # the touched pixels' flat indices in the box
        scale, obj = self._light_parts(ambient, direct)
        layers = np.zeros(((r1 - r0) * bw, 8), np.float32)   # shadow ratio, object RGBA, touched
        layers[:, :3] = 1.0
        layers[local, :3] = scale
        layers[local[self._io], 3:6] = obj
        layers[local[self._io], 6] = self.coverage
        layers[local, 7] = 1.0
        moved = move(layers.reshape(r1 - r0, bw, 8)).reshape(-1, 8)
        at = np.flatnonzero(moved[:, 7] > 0)    # the frame's pixels the change reaches (bilinear: all of them)
        part = moved[at]
        flat = (at // bw + r0) * w + at % bw + c0
        out = codes.reshape(-1, 3).copy()
        a = part[:, 6:7]
        bg = _linear(out[flat], tone_curve) * part[:, :3] * (1.0 - a) + part[:, 3:6]
        out[flat] = self._encoded(bg, np.arange(len(at)), a[:, 0], codes, out.dtype, tone_curve, frame_index)
        return out.reshape(h, w, 3)

    def _box_index(self, box: tuple[slice, slice]) -> NDArray[np.int64]:
        """The touched pixels' flat indices in ``box`` (kept for the last box and touched pixels: a steady
        camera's are the same from frame to frame)."""
        key = (box[0].start, box[0].stop, box[1].start, box[1].stop)
        kept = getattr(self, "_box_kept", None)
        if kept is None or kept[0] != key or kept[1] is not self.touched:
            rows, cols = np.divmod(self.touched, self.camera.width)
            kept = self._box_kept = (key, self.touched, (rows - key[0]) * (key[3] - key[2]) + cols - key[2])
        return kept[2]

    def _encoded(self, bg: NDArray, io: NDArray, coverage: NDArray, codes: NDArray, dtype, tone_curve: ToneCurve,
                 frame_index: int | None) -> NDArray:
        """Linear composite values ``bg`` as the frame's codes (its dtype), with the grain on the objects'
        share ``coverage`` of the pixels ``io``."""
        if dtype == np.uint8 and not self.grain:      # levels straight from the linear values: a table
            return encode_levels(tone_curve, bg)
        encoded = tone_curve.encode(np.maximum(bg, 0.0))
        if self.grain:          # the plate's noise on the objects' share of their pixels
            sigma = plate_noise(codes)
            rng = self._grain_rng if frame_index is None else np.random.default_rng((self._grain_seed, frame_index))
            encoded[io] += rng.standard_normal((len(io), 3)) * sigma * coverage[:, None]
        encoded = np.clip(encoded, 0.0, 1.0)
        if dtype == np.uint8:
            encoded = encoded * np.float32(255.0) + np.float32(0.5)
        return encoded

    def layers(self, codes: NDArray, ambient: NDArray, direct: NDArray,
               tone_curve: ToneCurve) -> tuple[NDArray[np.float32], NDArray[np.float32]]:
        """A compositor's layers of the frame, linear: the objects' RGBA premultiplied (H, W, 4) and the
        ratio by which the scene's light changes under them (H, W, 3; 1 where it does not), so that
        ``comp = plate * shadow * (1 - a) + object`` rebuilds :meth:`composite` (without grain)."""
        h, w = self.camera.height, self.camera.width
        _, scale, obj = self._frame_parts(codes, ambient, direct, tone_curve)
        shadow = np.ones((h * w, 3), np.float32)
        shadow[self.touched] = scale
        rgba = np.zeros((h * w, 4), np.float32)
        rgba[self.object_pixels, :3] = obj
        rgba[self.object_pixels, 3] = self.coverage
        return rgba.reshape(h, w, 4), shadow.reshape(h, w, 3)

    def object_mask(self) -> NDArray[np.float64]:
        """Coverage of each pixel by the objects, (H, W)."""
        return self.samples.coverage.reshape(self.camera.height, self.camera.width)


def _linear(plate: NDArray, tone_curve: ToneCurve) -> NDArray[np.float32]:
    """Code values (K, 3), in [0, 1] or uint8 levels, as linear light."""
    if plate.dtype == np.uint8:            # 8-bit levels (a live stream's frames): a table
        return np.take(tone_curve.decode(np.arange(256, dtype=np.float32) / np.float32(255.0)), plate)
    return tone_curve.decode(plate).astype(np.float32, copy=False)


NOISE_KERNEL = np.array([[1.0, -2.0, 1.0], [-2.0, 4.0, -2.0], [1.0, -2.0, 1.0]], np.float32)


def plate_noise(codes: NDArray) -> NDArray[np.float64]:
    """The frame's noise per channel, in code values (3,): Immerkaer's Laplacian-difference kernel, which
    cancels any locally planar image, over every other pixel, with the median absolute response
    (``0.6745 * 6 sigma`` for Gaussian noise) so that edges and texture weigh little."""
    out = np.zeros(3)
    unit = np.float32(1.0 / 255.0) if codes.dtype == np.uint8 else np.float32(1.0)
    for c in range(3):
        plane = np.ascontiguousarray(codes[..., c], np.float32) * unit
        resp = cv2.filter2D(plane, -1, NOISE_KERNEL)[1:-1:2, 1:-1:2]
        out[c] = float(np.median(np.abs(resp))) / (0.6745 * 6.0)
    return out


def _kept(store: dict, name: str, make):
    """``store[name]``, made by ``make()`` when it is not there yet."""
    if name not in store:
        store[name] = make()
    return store[name]


def _view_dirs(camera: Camera, points: NDArray) -> NDArray[np.float64]:
    """Unit directions from the camera to ``points``."""
    d = np.asarray(points, np.float64) - camera.position
    return d / np.maximum(np.linalg.norm(d, axis=1, keepdims=True), tol.tiny)


def _near_box(points: NDArray, box: NDArray, reach: float) -> NDArray[np.bool_]:
    p = np.nan_to_num(points, nan=1e30)
    d = np.maximum(np.maximum(box[0] - p, p - box[1]), 0.0)
    return np.linalg.norm(d, axis=1) <= reach


def _ratio_terms(rows: NDArray, n: int, num: tuple[NDArray, NDArray], den: tuple[NDArray, NDArray]
                 ) -> tuple[LinearLight, LinearLight, NDArray[np.int64]]:
    """The shadow ratio's numerator and denominator over all ``n`` touched pixels, float32 (read once a
    frame per touched pixel: half the bytes of float64): ``num``, ``den`` (ambient, direct parts) at
    ``rows``, 1 and 0 elsewhere (a ratio of exactly 1). And the rows whose denominator has (almost) no
    ambient part in some channel, or a term that is not finite: there a frame can divide ~0 by ~0, and
    :meth:`Compositor._frame_parts` keeps the rule that a ratio over a denominator <= tiny (or NaN) is 1."""
    parts = []
    for (ambient, direct) in (num, den):
        a, d = np.ones((n, 3), np.float32), np.zeros((n, 3), np.float32)
        a[rows], d[rows] = ambient, direct
        parts.append(LinearLight(a, d))
    finite = np.isfinite(np.hstack([p.ambient for p in parts] + [p.direct for p in parts])).all(axis=1)
    dark = np.flatnonzero(~(parts[1].ambient > tol.tiny / MIN_PA_FAST).all(axis=1) | ~finite)
    return parts[0], parts[1], dark


def _union(a: NDArray, b: NDArray, size: int) -> NDArray[np.int64]:
    """Sorted union of two index sets into ``range(size)`` (a mask: faster than ``np.union1d``)."""
    mask = np.zeros(size, bool)
    mask[a] = True
    mask[b] = True
    return np.flatnonzero(mask)


__all__ = ["rotation_matrix", "PlacedObjects", "place_objects", "placement_warnings", "unseen_object_warnings",
           "ObjectSamples",
           "object_samples", "Compositor"]
