"""The viewer's side panel: playback, status, sun override, display toggles, the ``[estimation]`` knobs,
the objects' placement, the scene's files; and the docked panel of pictures.

The knobs are made from the options schema (:func:`sunlit.options.knobs`):
one widget per option the schema marks as a knob, labelled with its
``scene.toml`` key, with the schema's range, step and help. The controls hold
no state of their own beyond the widgets; a change calls one of the
:class:`Actions` (which post jobs to the viewer's worker).
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from datetime import datetime
from typing import Any, Callable

import numpy as np
import viser
from numpy.typing import NDArray

from ..options import EstimationOptions, KnobSpec, from_knobs, knob_value, knobs
from ..scene import Frame, Scene
from ..validate import InputError
from .panels import PANORAMA_WIDTH

ESTIMATION_FOLDER = "Estimation ([estimation])"


@dataclass(frozen=True)
class Actions:
    """What the controls ask of the viewer."""

    post: Callable[[str], None]              # a job for the worker: "frame", "options", "place", "display"
    set_playing: Callable[[bool], None]
    visibility: Callable[[], None]           # the 3D toggles changed
    reset_placement: Callable[[], None]


def add_knob(gui: viser.GuiApi, knob: KnobSpec, value: Any) -> viser.GuiInputHandle:
    """One schema knob as a viser widget."""
    if knob.widget == "dropdown":
        return gui.add_dropdown(knob.label, knob.choices, initial_value=value, hint=knob.hint)
    if knob.widget == "slider":
        return gui.add_slider(knob.label, min=knob.lo, max=knob.hi, step=knob.step, initial_value=value,
                              hint=knob.hint)
    return gui.add_number(knob.label, initial_value=value, min=knob.lo, max=knob.hi, step=knob.step,
                          hint=knob.hint)


class Controls:
    """The widgets of one viewer page, laid out on ``gui``."""

    def __init__(self, gui: viser.GuiApi, scene: Scene, actions: Actions, *, sweep_text: str, placement: str,
                 files: str):
        self.gui = gui
        self.scene = scene
        self.actions = actions
        gui.configure_theme(control_width="large", show_share_button=False, brand_color=(230, 150, 30))
        self._playback(sweep_text)
        with gui.add_folder("Status"):
            self.status = gui.add_markdown("starting ...")
        self._sun()
        self._display()
        with gui.add_folder(ESTIMATION_FOLDER):
            self.specs = knobs(EstimationOptions)
            self.knobs = {}
            for spec in self.specs:
                h = add_knob(gui, spec, knob_value(scene.estimation, spec))
                h.on_update(lambda _: actions.post("options"))
                self.knobs[spec.label] = h
            gui.add_button("reset to scene.toml").on_click(lambda _: self.reset_knobs())
        with gui.add_folder("Object", expand_by_default=bool(scene.objects)):
            self.placement = gui.add_markdown(placement)
            gui.add_button("reset placement").on_click(lambda _: actions.reset_placement())
        with gui.add_folder("Scene files", expand_by_default=False):
            gui.add_markdown(files)
        self._pictures()

    def _playback(self, sweep_text: str) -> None:
        gui, n = self.gui, len(self.scene.frames.frames)
        with gui.add_folder("Playback"):
            buttons = gui.add_button_group("playback", ("play", "pause"))
            buttons.on_click(lambda ev: self.actions.set_playing(ev.target.value == "play"))
            self.speed = gui.add_slider("speed (frames/s)", min=0.5, max=30.0, step=0.5, initial_value=4.0)
            self.frame_slider = gui.add_slider("frame", min=0, max=max(n - 1, 1), step=1, initial_value=0,
                                               disabled=n < 2)
            self.frame_slider.on_update(lambda _: self.actions.post("frame"))
            self.sweep_text = self.gui.add_markdown(sweep_text)
            self.sweep_bar = self.gui.add_progress_bar(0.0, animated=True)

    def _sun(self) -> None:
        gui = self.gui
        with gui.add_folder("Sun"):
            self.override = gui.add_checkbox("override date/time", initial_value=False,
                                             hint="light the frame as if taken at this time (the sun model's input)")
            self.override_time = gui.add_text("sun time", initial_value=self.scene.frames.frames[0].time.isoformat(),
                                              hint="ISO 8601 with a UTC offset, e.g. 2005-05-27T19:30:00+02:00")
            self.override.on_update(lambda _: self.actions.post("frame"))
            self.override_time.on_update(lambda _: self.override.value and self.actions.post("frame"))

    def _display(self) -> None:
        gui = self.gui
        with gui.add_folder("Display"):
            self.show_axes = gui.add_checkbox("axes", initial_value=True)
            self.show_sun = gui.add_checkbox("sun direction and path", initial_value=True)
            self.show_samples = gui.add_checkbox("sample points", initial_value=True,
                                                 hint="blue: direct sample (in sun), green: ambient sample "
                                                      "(in shadow), purple: rejected")
            self.show_probes = gui.add_checkbox("probe grid", initial_value=False)
            for toggle in (self.show_axes, self.show_sun, self.show_probes):
                toggle.on_update(lambda _: self.actions.visibility())
            self.show_samples.on_update(lambda _: self.actions.post("display"))

    def _pictures(self) -> None:
        gui = self.gui
        panel = gui.add_panel()
        with panel.add_tab("Frame", viser.Icon.PHOTO):
            cam = self.scene.camera.camera
            self.composite_image = gui.add_image(np.zeros((cam.height, cam.width, 3), np.uint8),
                                                 label="composite (with the sample points)", format="png")
            self.envmap_image = gui.add_image(np.zeros((PANORAMA_WIDTH // 2, PANORAMA_WIDTH, 3), np.uint8),
                                              label="re-lit environment map", format="jpeg")
            self.plot_image = gui.add_image(np.full((440, 520, 3), 255, np.uint8),
                                            label="Pa and Pd over time (line: current frame)", format="png")
        panel.dock_left()
        panel.set_width(560)

    # ------------------------------------------------------------------ reading the widgets

    def options(self, base: EstimationOptions) -> EstimationOptions:
        """``base`` with the knobs' values, checked as ``scene.toml``'s are (:class:`InputError` else)."""
        return from_knobs(base, {label: h.value for label, h in self.knobs.items()})

    def reset_knobs(self) -> None:
        """Knobs back to the scene file's ``[estimation]``."""
        for spec in self.specs:
            self.knobs[spec.label].value = knob_value(self.scene.estimation, spec)

    def frame_and_sun(self, frame: Frame, sun: NDArray,
                      sun_at: Callable[[datetime], NDArray]) -> tuple[Frame, NDArray]:
        """``frame`` and its sun, or with the time the Sun panel overrides it with (and that time's sun)."""
        if not self.override.value:
            return frame, sun
        text = self.override_time.value.strip()
        try:
            when = datetime.fromisoformat(text)
        except ValueError:
            raise InputError(None, "sun time", f"expected ISO 8601 like 2005-05-27T14:00:00+02:00, got {text!r}") \
                from None
        if when.tzinfo is None:
            raise InputError(None, "sun time", f"give a UTC offset (e.g. +02:00), got {text!r}")
        return replace(frame, time=when), sun_at(when)

    # ------------------------------------------------------------------ the background sweep's progress

    def sweep_started(self, frames: int) -> None:
        """The sweep restarted: the progress bar from 0."""
        self.sweep_bar.value = 0.0
        self.sweep_bar.visible = True
        self.sweep_text.content = f"estimating all {frames} frames for the plot ..."

    def sweep_progress(self, done: int, frames: int, finished: bool) -> None:
        """``done`` of ``frames`` estimated; the bar gives way to a line when ``finished``."""
        self.sweep_bar.value = 100.0 * done / max(frames, 1)
        if finished:
            self.sweep_bar.visible = False
            self.sweep_text.content = f"plot: all {done} frames estimated"
