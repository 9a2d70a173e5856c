"""The viewer's 3D scene: the site's geometry, the camera's frustum, the sun and its path, the probes, the objects.

The view centres on what the camera looks at (the objects, else the point on
its axis where it meets the geometry); the sun is drawn on a dome as far away
as the camera. Each object has a transform gizmo; :meth:`Scene3D.overrides`
reads their placement for :meth:`sunlit.pipeline.Runner.place`.
"""

from __future__ import annotations

from datetime import date, datetime
from typing import Any, Callable

import numpy as np
import viser
from numpy.typing import NDArray
from viser import transforms as tf

from ..pipeline import Runner, sun_path
from ..scene import Scene, SceneObject
from ..shade import rotation_degrees, rotation_matrix

SUN_COLOUR = (255, 190, 40)
PATH_COLOUR = (240, 140, 30)
PROBE_COLOUR = (60, 140, 255)
INVALID_PROBE_COLOUR = (150, 150, 150)


def _wxyz(rotation_deg: NDArray) -> NDArray:
    return tf.SO3.from_matrix(rotation_matrix(rotation_deg)).wxyz


class Scene3D:
    """The 3D scene of one viewer, on ``server``; ``on_moved(event)`` is called when a gizmo moves."""

    def __init__(self, server: viser.ViserServer, scene: Scene, runner: Runner, *,
                 on_moved: Callable[[Any], None], show_probes: bool = False):
        self.server = server
        self.scene = scene
        self.runner = runner
        sc = server.scene
        sc.set_up_direction("+z")
        cam = scene.camera.camera
        self.centre = self._centre()
        self.radius = max(float(np.linalg.norm(cam.position - self.centre)), 1.0)
        sc.add_mesh_simple("/scene/geometry", scene.mesh.vertices.astype(np.float32),
                           scene.mesh.faces.astype(np.uint32), color=(185, 180, 170), flat_shading=True,
                           side="double")
        self.axes = sc.add_frame("/axes", axes_length=self.radius * 0.15, axes_radius=self.radius * 0.004)
        self.frustum = sc.add_camera_frustum(
            "/scene/camera", fov=2.0 * np.arctan(cam.height / 2.0 / cam.fy), aspect=cam.width / cam.height,
            scale=self.radius * 0.15, color=(40, 40, 40), wxyz=tf.SO3.from_matrix(cam.rotation).wxyz,
            position=cam.position)
        self.sun_line = None
        self.sun_disc = None
        self.path_line = None
        self.probe_cloud = None
        self._path_day: date | None = None
        self.gizmos = [self._add_object(i, obj, on_moved) for i, obj in enumerate(scene.objects)]
        self.show_probes(show_probes)
        back = cam.position - self.centre
        cam_pos = self.centre + 1.6 * back + np.array([0.0, 0.0, 0.6 * self.radius])
        server.initial_camera.position = tuple(cam_pos)
        server.initial_camera.look_at = tuple(self.centre)

    def _centre(self) -> NDArray[np.float64]:
        if self.scene.objects:
            return np.mean([o.position for o in self.scene.objects], axis=0)
        cam = self.scene.camera.camera
        hit = self.runner.caster.cast(cam.position[None], cam.rotation[:, 2][None])
        depth = float(hit.distance[0]) if np.isfinite(hit.distance[0]) else 10.0
        return cam.position + depth * cam.rotation[:, 2]

    def _add_object(self, i: int, obj: SceneObject,
                    on_moved: Callable[[Any], None]) -> viser.TransformControlsHandle:
        sc = self.server.scene
        g = sc.add_transform_controls(f"/objects/{i}", scale=max(self.radius * 0.08, 0.5), depth_test=False,
                                      position=obj.position, wxyz=_wxyz(obj.rotation_deg))
        albedo = np.asarray(obj.albedo if obj.albedo is not None else (0.7, 0.7, 0.7))
        colour = tuple(int(c) for c in np.clip(albedo ** (1 / 2.2) * 255, 0, 255))
        sc.add_mesh_simple(f"/objects/{i}/mesh", (obj.mesh.vertices * obj.scale).astype(np.float32),
                           obj.mesh.faces.astype(np.uint32), color=colour)
        g.on_update(on_moved)
        return g

    # ------------------------------------------------------------------ updates

    def show_frame(self, image: NDArray[np.uint8]) -> None:
        """The frustum shows the composite."""
        self.frustum.image = image

    def show_sun(self, sun: NDArray, when: datetime, visible: bool) -> None:
        """The sun's direction (moved, not re-added: one update per frame) and its path for ``when``'s day."""
        sc = self.server.scene
        tip = self.centre + self.radius * sun
        segment = np.array([[self.centre, tip]], np.float32)
        if self.sun_line is None:
            self.sun_line = sc.add_line_segments("/sun/direction", segment, colors=SUN_COLOUR,
                                                 thickness=self.radius * 0.006, visible=visible)
            self.sun_disc = sc.add_icosphere("/sun/disc", radius=self.radius * 0.03, color=SUN_COLOUR,
                                             position=tuple(tip), visible=visible)
        else:
            self.sun_line.points = segment
            self.sun_disc.position = tuple(tip)
        day = when.date()
        if day != self._path_day:
            path = self.centre + self.radius * sun_path(self.scene, when)
            if len(path) > 1:
                segs = np.stack([path[:-1], path[1:]], axis=1).astype(np.float32)
                self.path_line = sc.add_line_segments("/sun/path", segs, colors=PATH_COLOUR,
                                                      thickness=self.radius * 0.003, visible=visible)
            self._path_day = day

    def show_probes(self, visible: bool) -> None:
        """The runner's probe grid (re-added: it moves with the objects); grey where a probe is invalid."""
        probes = self.runner.probes
        if probes is None:
            return
        valid = probes.transfer.valid
        colours = np.where(valid[:, None], np.array([PROBE_COLOUR]), np.array([INVALID_PROBE_COLOUR]))
        self.probe_cloud = self.server.scene.add_point_cloud(
            "/probes", probes.grid.positions.astype(np.float32), colours.astype(np.uint8),
            point_size=max(self.radius * 0.006, 0.03), point_shape="circle", visible=visible)

    def set_visible(self, *, axes: bool, sun: bool, probes: bool) -> None:
        """Show or hide the axes, the sun (direction, disc, path) and the probes."""
        self.axes.visible = axes
        for h in (self.sun_line, self.sun_disc, self.path_line):
            if h is not None:
                h.visible = sun
        if self.probe_cloud is not None:
            self.probe_cloud.visible = probes

    # ------------------------------------------------------------------ the objects' placement

    def overrides(self) -> dict[int, dict[str, NDArray]]:
        """Object index -> the position and rotation its gizmo gives it."""
        return {i: {"position": np.asarray(g.position, float),
                    "rotation_deg": rotation_degrees(tf.SO3(np.asarray(g.wxyz)).as_matrix())}
                for i, g in enumerate(self.gizmos)}

    def reset_placement(self) -> None:
        """Gizmos back to the scene file's placement."""
        for g, obj in zip(self.gizmos, self.scene.objects):
            g.position = obj.position
            g.wxyz = _wxyz(obj.rotation_deg)
