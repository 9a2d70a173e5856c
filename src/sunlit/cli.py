"""Command line: ``sunlit prepare|estimate|run|view|eval|demo|bench|calibrate|hdr|export|init``.

Exit codes: 0 success, 2 bad input (one line naming the file and key, no
traceback), 1 internal error.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import re
import sys
from collections import Counter
from pathlib import Path

from . import __version__
from .bench import bench_estimate, bench_export, bench_prepare, bench_run
from .bench_batch import bench_batch
from .bench_live import bench_live
from .calibrate import (SNAP_RADIUS_PX, SUGGEST_GRID_PX, Assessment, Calibration, assess, calibrate, pair_records,
                        read_pairs, scene_camera, snap_pixels, suggest_corners, suggestion_csv, suggestion_image,
                        write_pose)
from .export import check_formats, export_sequence
from .hdr import make_hdr, parse_exposures
from .evaluate import run_eval, summary_lines
from .geometry import RayCaster
from .init import init_bundle
from .io.atomic import write_text
from .io.images import write_png
from .io.stream import Backoff
from .live import LiveOptions, live_options, run_live
from .linalg import cores, single_threaded_blas
from .options import CompositeOptions, EstimationOptions, add_cli_flags, apply_cli_flags
from .pipeline import frame_source, output_folder, run_estimate, run_run, scene_rows
from .prepare import Prepared, default_cache_dir, prepare
from .report import found_lines
from .scene import Scene, bundled_scene, load_scene
from .validate import InputError

RAY_CONNECT_S = 5.0       # seconds sunlit batch --ray waits for the head's port to answer

# a value that starts with a minus: one number or a comma list ("-1,-6,1.6", "-2.5e-3")
_NUMBER = r"(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?"
NEGATIVE_VALUE = re.compile(rf"-{_NUMBER}(?:,\s*[-+]?{_NUMBER})*")
PLAIN_NEGATIVE = re.compile(r"-\d+|-\d*\.\d+")      # what argparse itself takes for a number


def _sun_method_line(prep: Prepared) -> str:
    """How the capture's sun was had, with the measurement's support and spread."""
    src = prep.sun_irradiance_source
    part = prep.info.get("sun_measurement", {}).get("sun_irradiance_methods", {}).get(src)
    if not part:
        return src
    key, unit = {"regions": ("regions", "regions"), "pairs": ("pairs", "shadow-edge pairs"),
                 "sun-disc": ("pixels", "pixels of the sun's disc")}[src]
    spread = max(part["spread"])
    return f"measured from {part[key]} {unit}, spread {spread:.1%}"


def _print_prepare_summary(scene: Scene, prep: Prepared, cache_dir: Path, reused: bool) -> None:
    record = json.loads((cache_dir / "prepare.json").read_text())
    print(f"{'cache is current: reused' if reused else 'prepared'} {scene.root}")
    print(f"  sun irradiance at capture ({_sun_method_line(prep)}): "
          + ", ".join(f"{x:.4g}" for x in prep.sun_irradiance))
    for line in found_lines(prep.info):
        print(f"  {line}")
    total = record.get("seconds", {}).get("total")
    if total is not None:
        print(f"  offline stage took {total:.1f} s ({prep.info.get('rays_cast', 0) / 1e6:.1f} M rays)")
    for w in prep.info.get("warnings", []):
        print(f"warning: {w}", file=sys.stderr)
    print(f"  maps:    {cache_dir / 'maps'}")
    print(f"  report:  {cache_dir / 'report'}")
    print(f"  summary: {cache_dir / 'prepare.json'}")


def cmd_prepare(args: argparse.Namespace) -> int:
    scene = load_scene(args.scene)
    cache_dir = Path(args.cache) if args.cache else default_cache_dir(scene)
    prep, reused = prepare(scene, cache_dir=cache_dir, force=args.force, progress=not args.quiet,
                           report=not args.no_report)
    _print_prepare_summary(scene, prep, cache_dir, reused)
    return 0


def _estimation_options(scene: Scene, args: argparse.Namespace) -> EstimationOptions:
    """The scene's ``[estimation]`` with the command line's flags (``--model``, ``--filter``, ...) applied."""
    return apply_cli_flags(scene.estimation, args)


def _print_estimate_summary(rows: list[dict], out: Path) -> None:
    statuses = Counter(r["status"] for r in rows)
    print(f"estimated {len(rows)} frames: " + ", ".join(f"{n} {s}" for s, n in sorted(statuses.items())))
    for r in rows:
        if r["status"] != "ok" and r.get("advice"):
            print(f"  frame {r['frame']}: {r['status']}: {r['advice']}")
    print(f"  {out / 'estimates.csv'}")
    print(f"  {out / 'estimates.jsonl'}")
    print(f"  {out / 'estimates.png'}")


def cmd_estimate(args: argparse.Namespace) -> int:
    scene = load_scene(args.scene)
    out = output_folder(args.out)
    rows = run_estimate(scene, out, cache_dir=Path(args.cache) if args.cache else None,
                        albedo_path=args.albedo, options=_estimation_options(scene, args),
                        progress=not args.quiet, resume=args.resume)
    _print_estimate_summary(rows, out)
    return 0


def _with_composite_flags(scene: Scene, args: argparse.Namespace) -> Scene:
    """The scene with the command line's ``[composite]`` flags (``--grain``) applied."""
    return dataclasses.replace(scene, composite=apply_cli_flags(scene.composite, args))


def cmd_run(args: argparse.Namespace) -> int:
    scene = _with_composite_flags(load_scene(args.scene), args)
    if args.live:
        return _run_live(scene, args)
    out = output_folder(args.out)
    if not scene.objects:
        print("sunlit run: the scene has no [[objects]]: the composite is the input sequence", file=sys.stderr)
    rows = run_run(scene, out, cache_dir=Path(args.cache) if args.cache else None, albedo_path=args.albedo,
                   options=_estimation_options(scene, args), progress=not args.quiet, resume=args.resume,
                   save_frames=args.save_frames)
    _print_estimate_summary(rows, out)
    print(f"  {out / 'composite.mp4'}")
    if args.save_frames:
        print(f"  {out / 'composite'}/NNNN.png")
    return 0


def _live_options(scene: Scene, args: argparse.Namespace) -> LiveOptions:
    """The live flags of ``sunlit run`` and ``sunlit view`` (checked: exit 2 on a bad one)."""
    return live_options(scene, clock=args.clock, start=args.start, speed=args.speed, duration=args.duration,
                        segment_seconds=args.segment_seconds, resume=getattr(args, "resume", False),
                        backoff=Backoff(give_up=args.give_up))


def _run_live(scene: Scene, args: argparse.Namespace) -> int:
    """``sunlit run --live URL``: the stream's frames as they come (SPEC §15)."""
    if args.save_frames:
        raise InputError(None, "--save-frames", "is for a bundle's frames; a live run writes DIR/segments/ and "
                         "DIR/latest.jpg")
    opts = _live_options(scene, args)
    out = output_folder(args.out)
    import signal

    def stop(signum, frame):                  # a service manager's stop: as Ctrl-C, the outputs closed
        raise KeyboardInterrupt
    signal.signal(signal.SIGTERM, stop)
    try:
        stats = run_live(scene, out, args.live, opts, cache_dir=Path(args.cache) if args.cache else None,
                         estimation=_estimation_options(scene, args), progress=not args.quiet)
    except KeyboardInterrupt:
        print(f"stopped; the frames done are in {out / 'estimates.csv'} and {out / 'segments'}", file=sys.stderr)
        return 0
    lat = stats.latency_ms or {}
    print(f"live: {stats.frames} frames in {stats.seconds:.1f} s ({stats.fps:.1f} frames/s), {stats.dropped} "
          f"dropped, {stats.connections} connection(s), {stats.sun_moves} sun moves; latency p50 {lat.get('p50')} "
          f"ms, p99 {lat.get('p99')} ms")
    for name in ("estimates.csv", "estimates.jsonl", "segments.csv", "latest.jpg", "live.json"):
        print(f"  {out / name}")
    return 0


def cmd_eval(args: argparse.Namespace) -> int:
    scene = _with_composite_flags(load_scene(args.scene), args)
    out = output_folder(args.out)
    result = run_eval(scene, out, cache_dir=Path(args.cache) if args.cache else None, albedo_path=args.albedo,
                      options=_estimation_options(scene, args), progress=not args.quiet)
    print("\n".join(summary_lines(result)))
    print(f"  {out / 'eval.json'}")
    print(f"  {out / 'estimates_vs_truth.png'}")
    return 0


def cmd_demo(args: argparse.Namespace) -> int:
    scene = load_scene(bundled_scene())
    out = output_folder(args.out)
    cache_dir = out / "prepared"
    prep, reused = prepare(scene, cache_dir=cache_dir, force=args.force, progress=not args.quiet)
    _print_prepare_summary(scene, prep, cache_dir, reused)
    rows = run_run(scene, out, cache_dir=cache_dir, progress=not args.quiet, save_frames=True)
    _print_estimate_summary(rows, out)
    result = run_eval(scene, out, cache_dir=cache_dir, progress=not args.quiet)
    print("against the path-traced truth:")
    print("  " + "\n  ".join(summary_lines(result)))
    print(f"demo outputs are under {out.resolve()}:")
    print(f"  video:  {(out / 'composite.mp4').resolve()}  (the statue composited into the time-lapse)")
    print(f"  frames: {(out / 'composite').resolve()}/NNNN.png")
    print(f"  CSV:    {(out / 'estimates.csv').resolve()}")
    print(f"  plots:  {(out / 'estimates.png').resolve()}, {(out / 'estimates_vs_truth.png').resolve()}")
    print(f"  eval:   {(out / 'eval.json').resolve()}")
    return 0


def _size(text: str) -> tuple[int, int]:
    """``--size WxH``: a width and a height that crops the courtyard's 4:3 at that width (exit 2 otherwise)."""
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise InputError(None, "--size", f"expected WIDTHxHEIGHT, e.g. 1920x1080, got {text!r}") from None
    if not (16 <= w <= 8192 and 0 < h <= w * 3 // 4):
        raise InputError(None, "--size", f"{w}x{h}: width 16..8192 and a height of at most 3/4 of it")
    return w, h


def _triangles(text: str | None) -> int | None:
    """``--triangles N``: a whole number of site triangles, 100 to 20 million (exit 2 otherwise)."""
    if text is None:
        return None
    try:
        n = int(float(text)) if float(text).is_integer() else -1
    except ValueError:
        n = -1
    if not 100 <= n <= 20_000_000:
        raise InputError(None, "--triangles", f"{text!r}: give a whole number of triangles, 100 to 20000000")
    return n


def cmd_bench(args: argparse.Namespace) -> int:
    if args.stage == "live":
        for flag, value in (("--seconds", args.seconds), ("--fps", args.fps)):
            if not (value > 0 and value < float("inf")):
                raise InputError(None, flag, f"is {value}: give a positive number")
        return bench_live(size=_size(args.size) if args.size else None, seconds=args.seconds, fps=args.fps,
                          out=Path(args.out) if args.out else None, small=args.small,
                          keep=Path(args.keep) if args.keep else None)
    if args.stage == "batch":
        for flag, value, least in (("--frames", args.frames, 2), ("--workers", args.workers, 1)):
            if value < least:
                raise InputError(None, flag, f"is {value}: give {least} or more")
        return bench_batch(frames=args.frames, workers=args.workers, size=_size(args.size) if args.size else None,
                           repeats=args.repeats, out=Path(args.out) if args.out else None, small=args.small,
                           keep=Path(args.keep) if args.keep else None)
    if args.stage == "run":
        return bench_run(repeats=args.repeats, out=Path(args.out) if args.out else None, small=args.small,
                         path_tracer=not args.no_path_tracer, size=_size(args.size) if args.size else None,
                         triangles=_triangles(args.triangles))
    bench = {"prepare": bench_prepare, "estimate": bench_estimate, "export": bench_export}[args.stage]
    return bench(repeats=args.repeats, out=Path(args.out) if args.out else None, small=args.small)


def _calibration_scene(path: Path) -> tuple[Scene | None, str]:
    """The scene, for what calibration does beyond the fit (the first frame, the model, the objects),
    or None and why not: a bundle still being made (``sunlit init`` leaves the pose out) need not load."""
    try:
        return load_scene(path), ""
    except InputError as exc:
        return None, str(exc)


def cmd_calibrate(args: argparse.Namespace) -> int:
    if args.suggest:
        return _calibrate_suggest(args)
    camera, scene_file = scene_camera(Path(args.scene), fit_fov=args.fit_fov)   # the pose may still be missing
    pairs = read_pairs(Path(args.points), camera)
    scene, why = _calibration_scene(Path(args.scene))
    warnings = [f"{why}: without a scene that loads the pixels are not snapped to the first frame, and the "
                "uncertainty is shown at the image's corners only, at the pairs' mean depth"] if why else []
    snapped = None
    if scene is not None and args.snap:
        codes, error = frame_source(scene).first()
        if codes is None:
            warnings.append(f"the first frame cannot be read ({error}): the pixels are not snapped")
        else:
            uv, snapped = snap_pixels(codes, pairs.uv)
            pairs = dataclasses.replace(pairs, uv=uv)
    calib = calibrate(camera, pairs, fit_fov=args.fit_fov, fit_distortion=args.fit_distortion,
                      path=Path(args.points))
    caster = RayCaster(scene.mesh.vertices, scene.mesh.faces) if scene is not None else None
    found = assess(calib, pairs, scene.objects if scene is not None else [], caster)
    for w in warnings + found.warnings:
        print(f"warning: {w}", file=sys.stderr)
    if args.write:
        write_pose(scene_file, calib)
    records = pair_records(calib, pairs, snapped)
    if args.json:
        print(json.dumps({**calib.record(), "pairs": records, **found.record()}))
    else:
        _print_calibration(calib, records, found, scene_file, args)
    return 0


def _print_calibration(calib: Calibration, records: list[dict], found: Assessment, scene_file: Path,
                       args: argparse.Namespace) -> None:
    """``sunlit calibrate``'s summary: the pose, then every pair, then the uncertainty where it matters."""
    fmt = ", ".join
    print(f"camera from {len(records)} pairs: {len(calib.inliers)} inliers, RMS {calib.rms_px:.2f} px")
    print(f"  position = [{fmt(f'{x:.4f}' for x in calib.camera.position)}]  (+- {calib.position_sd_m:.3f} m)")
    print(f"  look_at  = [{fmt(f'{x:.4f}' for x in calib.look_at)}]")
    print(f"  up       = [{fmt(f'{x:.5f}' for x in calib.up)}]")
    print(f"  fov_deg  = {calib.fov_deg:.3f}" + (f"  (+- {calib.fov_sd_deg:.3f})" if "fov" in calib.fitted
                                               else " (the scene's)"))
    if "k1k2" in calib.fitted:
        print(f"  k1, k2   = {calib.camera.distortion[0]:.5g}, {calib.camera.distortion[1]:.5g}")
    if calib.outliers:
        print(f"  outliers (CSV data rows, 0-based): {fmt(str(k) for k in calib.outliers)}")
    print(f"  written to {scene_file}" if args.write else "  (--write puts it into scene.toml)")
    snap = "how far it snapped onto a corner of the first frame" if args.snap else "as picked"
    print(f"pairs: CSV data row, the pixel fitted ({snap}), its reprojection residual")
    print(f"  {'row':>5} {'u':>8} {'v':>8} {'snapped':>9} {'residual':>9}")
    for r in records:
        moved = "-" if r["snapped_px"] is None else f"{r['snapped_px']:.2f} px"
        residual = "behind" if r["residual_px"] is None else f"{r['residual_px']:.2f} px"
        print(f"  {r['row']:>5} {r['u']:>8.2f} {r['v']:>8.2f} {moved:>9} {residual:>9}  "
              f"{'inlier' if r['inlier'] else 'outlier'}")
    print("reprojection uncertainty (1 sd):")
    for line in found.lines():
        print(f"  {line}")


def _calibrate_suggest(args: argparse.Namespace) -> int:
    """``sunlit calibrate SCENE --suggest``: model corners to click, drawn on the first frame, and the CSV
    to fill in, from the scene's pose as it stands."""
    try:
        scene = load_scene(Path(args.scene))
    except InputError as exc:
        if exc.key in ("camera.position", "camera.look_at"):
            raise InputError(exc.file, exc.key, f"{exc.message}: --suggest projects the model with the scene's "
                             "pose; a rough one will do (sunlit init --camera-position X,Y,Z --look-at X,Y,Z)"
                             ) from None
        raise
    out = output_folder(args.out or scene.root / ".sunlit" / "calibrate")
    codes, error = frame_source(scene).first()
    if codes is None:
        raise InputError(scene.file, "frames", f"the first frame cannot be read: {error}")
    xyz, uv = suggest_corners(scene.camera.camera, scene.mesh, RayCaster(scene.mesh.vertices, scene.mesh.faces))
    if not len(xyz):
        raise InputError(scene.file, "camera", "no corner of the model is in view under this pose: check "
                         "position, look_at and fov_deg")
    write_png(out / "suggest.png", suggestion_image(codes, uv))
    write_text(out / "suggest.csv", suggestion_csv(xyz, uv))
    print(f"{len(xyz)} model corners, projected with the scene's pose onto the first frame: {out / 'suggest.png'}")
    print(f"  write the pixel each numbered corner is at in the frame (u, v; the grid is every {SUGGEST_GRID_PX} px) "
          f"into {out / 'suggest.csv'}: the most spread come first, a dozen or more of them make a good set")
    print(f"  then: sunlit calibrate {args.scene} --points {out / 'suggest.csv'} --write  (and --fit-fov where "
          "the field of view is a guess)")
    return 0


def cmd_hdr(args: argparse.Namespace) -> int:
    exposures = parse_exposures(args.exposures) if args.exposures else None
    report = make_hdr(Path(args.out), [Path(p) for p in args.images], exposures, align=not args.no_align)
    if args.json:
        print(json.dumps(report))
        return 0
    shots = report["shots"]
    print(f"wrote {report['out']} ({report['width']}x{report['height']}, linear, in the frame of "
          f"{report['reference']}) from {len(shots)} shots")
    for s in shots:
        moved = "not registered: kept its neighbour's shift" if not s["registered"] else \
            f"moved {s['shift_px'][0]:+.2f}, {s['shift_px'][1]:+.2f} px"
        dev = s["median_log_deviation"]
        print(f"  {Path(s['file']).name}: {s['exposure_s']:.6g} s, {moved}, " + (
            "no usable pixel (clipped or black throughout)" if dev is None
            else f"median deviation from the merge {100 * dev:.1f} %"))
    if report["clipped_pixels"]:
        print(f"  {report['clipped_pixels']} pixels clipped in every shot (the sun?): set to the peak "
              f"{report['clipped_value']:.4g} so prepare treats them as clipped; mask in {report['clipped_mask']}")
    if report["dark_pixels"]:
        print(f"  {report['dark_pixels']} pixels black in every shot: taken from the longest, noisy")
    return 0


def cmd_export(args: argparse.Namespace) -> int:
    formats = check_formats(args.format)
    scene = load_scene(args.scene)
    out = output_folder(args.out)
    cache = Path(args.cache) if args.cache else None
    src = Path(args.from_dir) if args.from_dir else None
    if src is not None and not (src / "estimates.jsonl").is_file():
        raise InputError(src, "--from", "holds no estimates.jsonl: give a sunlit run or estimate output folder")
    rows = scene_rows(scene, src, "--from") if src is not None else None
    for line in export_sequence(scene, out, formats, cache_dir=cache, rows=rows, progress=not args.quiet):
        print(line)
    return 0


def _vector(text: str) -> list[float]:
    """``X,Y,Z`` of a flag as three numbers (argparse reports a bad one as exit 2)."""
    parts = [float(x) for x in text.split(",")]
    if len(parts) != 3:
        raise argparse.ArgumentTypeError(f"expected X,Y,Z (three numbers), got {text!r}")
    return parts


def _heading(text: str) -> float | str:
    """``--heading``: degrees, or ``auto`` (argparse reports a bad one as exit 2)."""
    if text == "auto":
        return text
    try:
        value = float(text)
    except ValueError:
        value = math.nan
    if not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"expected degrees or auto, got {text!r}")
    return value


def cmd_init(args: argparse.Namespace) -> int:
    found = init_bundle(Path(args.dir), force=args.force, mesh=args.mesh, panorama=args.panorama, video=args.video,
                        latitude=args.latitude, longitude=args.longitude, elevation_m=args.elevation_m,
                        timezone=args.timezone, envmap_position=args.envmap_position, captured_at=args.captured_at,
                        heading=args.heading, position=args.camera_position, look_at=args.look_at,
                        fov_deg=args.fov_deg, start=args.start, interval_s=args.interval_s)
    for p in found.written:
        print(f"wrote {p}")
    if found.missing:
        print("still missing (marked TODO in scene.toml):")
        for m in found.missing:
            print(f"  {m}")
    if found.rough:
        print("still rough or to do:")
        for m in found.rough:
            print(f"  {m}")
    if found.missing:
        print(f"then: sunlit prepare {args.dir}")
    else:         # never "complete": init places no object, and a pose it has is one typed in
        print(f"nothing missing: sunlit prepare {args.dir}, then sunlit run {args.dir} --out OUT, run it as it is; "
              "the above is what is left")
    return 0


def cmd_view(args: argparse.Namespace) -> int:
    try:
        from .viewer import serve
    except ImportError as exc:      # viser is a dependency; a broken install says what is missing
        raise InputError(None, None, f"the viewer needs viser: {exc} (pip install viser)") from None
    scene = load_scene(args.scene)
    if args.live:
        return _view_live(scene, args)
    return serve(scene, host=args.host, port=args.port, cache_dir=Path(args.cache) if args.cache else None,
                 out_dir=Path(args.out) if args.out else None, progress=not args.quiet)


def _view_live(scene: Scene, args: argparse.Namespace) -> int:
    """``sunlit view SCENE --live URL``: ``sunlit run --live`` (its outputs in --out DIR) with a page showing it."""
    from .viewer.live import serve_live

    if not args.out:
        raise InputError(None, "--out", "is needed with --live: the folder the live run writes (its rows, "
                         "segments and latest.jpg, as sunlit run --live writes them)")
    opts = _live_options(scene, args)
    return serve_live(scene, output_folder(args.out), args.live, opts, host=args.host, port=args.port,
                      cache_dir=Path(args.cache) if args.cache else None, progress=not args.quiet)


def _add_calibrate(sub: argparse._SubParsersAction) -> None:
    sc = sub.add_parser("calibrate", help="the camera's pose (and with --fit-fov its field of view) from 2D-3D point "
                        "pairs clicked in a frame and on the model; robust to gross outliers")
    sc.add_argument("scene", help="scene bundle folder (holding scene.toml) or the .toml file")
    given = sc.add_mutually_exclusive_group(required=True)
    given.add_argument("--points", metavar="PAIRS.csv",
                       help="columns u,v,x,y,z: pixels (pixel centres at +0.5, SPEC §3) and world ENU metres; rows "
                       "with u, v empty are skipped, other columns ignored")
    given.add_argument("--suggest", action="store_true", help="no fit: draw model corners to click on the first "
                       "frame (the scene's pose, however rough), DIR/suggest.png, and write DIR/suggest.csv to fill "
                       "in and pass to --points")
    sc.add_argument("--out", metavar="DIR", help="--suggest's folder (default SCENE/.sunlit/calibrate)")
    sc.add_argument("--snap", action="store_true", help="move each picked pixel onto a clear corner of the first "
                    f"frame within {SNAP_RADIUS_PX:g} px before the fit (default: as picked; it helps picks a pixel "
                    "or more off real corners, and on small frames costs careful picks)")
    sc.add_argument("--fit-fov", action="store_true", help="fit the field of view too")
    sc.add_argument("--fit-distortion", action="store_true", help="fit the radial distortion k1, k2 too "
                    "(20 or more pairs reaching the image's corners)")
    sc.add_argument("--write", action="store_true", help="put the pose into scene.toml, keeping its comments")
    sc.add_argument("--json", action="store_true", help="print one JSON object (position, look_at, up, fov_deg, "
                    "rms_px, inliers, outliers, pairs, objects_sd_px, corners_sd_px)")
    sc.set_defaults(func=cmd_calibrate)


def _add_hdr(sub: argparse._SubParsersAction) -> None:
    sh = sub.add_parser("hdr", help="a linear HDR panorama (EXR) from bracketed 8-bit shots: camera response "
                        "recovered, hand-held shots aligned, pixels clipped in every shot flagged")
    sh.add_argument("out", metavar="OUT.exr", help="the EXR to write (the clipped pixels' mask goes beside it, "
                    "OUT_clipped.png)")
    sh.add_argument("images", nargs="+", metavar="IMAGE", help="the shots, JPEG or PNG, 8-bit, any order")
    sh.add_argument("--exposures", metavar="T1,T2,...", help="exposure times in seconds, in the images' order "
                    "(numbers or fractions like 1/250; default: each image's EXIF ExposureTime)")
    sh.add_argument("--no-align", action="store_true", help="the shots are already aligned (a tripod)")
    sh.add_argument("--json", action="store_true", help="print one JSON object (shots, shifts, response, clipped)")
    sh.set_defaults(func=cmd_hdr)


def _add_export(sub: argparse._SubParsersAction) -> None:
    se = sub.add_parser("export", help="the estimated light for other tools: lighting.json (sun, sky and "
                        "environment SH9 in three.js terms, probes), EXR layers, USD, glTF")
    se.add_argument("scene", help="scene bundle folder (holding scene.toml) or the .toml file")
    se.add_argument("--out", required=True, metavar="DIR", help="output folder")
    se.add_argument("--format", default="json", help="comma-separated: json (lighting.json), exr (per-frame "
                    "layers for a compositor), usd (scene.usda: sun, dome, site, camera, objects), gltf (scene.glb: "
                    "the animated sun, site, objects); default json")
    se.add_argument("--from", dest="from_dir", metavar="RUN_DIR", help="a sunlit run/estimate output folder "
                    "whose estimates are exported (default: estimate the sequence first, into DIR)")
    se.add_argument("--cache", metavar="DIR", help="prepare cache folder (default SCENE/.sunlit)")
    se.add_argument("--quiet", action="store_true", help="no progress bars")
    se.set_defaults(func=cmd_export)


def cmd_batch(args: argparse.Namespace) -> int:
    from .batch import load_jobs, plan, plan_lines

    jobs = load_jobs(args.jobs)                     # every problem of the file before anything runs
    if args.workers is not None and args.workers < 1:
        raise InputError(None, "--workers", f"is {args.workers}: give 1 or more CPUs")
    chunks = plan(jobs, args.workers or cores())
    if args.dry_run:
        print("\n".join(plan_lines(jobs, chunks)))
        return 0
    if args.ray:
        _check_ray_head(args.ray)
    try:
        import ray  # noqa: F401  (the engine: an optional extra)
    except ImportError:
        raise InputError(None, None, "sunlit batch runs on Ray: pip install 'sunlit[batch]' (or ray)") from None
    from .batch_run import run_batch

    out = output_folder(args.out)
    summary = run_batch(jobs, chunks, out, workers=args.workers, address=args.ray, progress=not args.quiet)
    for job in summary["jobs"]:
        print(f"{job['name']}: {job['status']}, {job['frames']} frames in {job['chunks']} chunks "
              f"({job['seconds']:.1f} s of work)")
    print(f"  {out / 'batch.json'}")
    return 0 if all(j["status"] == "done" for j in summary["jobs"]) else 1


def _add_view(sub: argparse._SubParsersAction) -> None:
    sv = sub.add_parser("view", help="web viewer on localhost: playback, live [estimation] knobs, composite with "
                        "the sample points, re-lit environment map, Pa/Pd plots, 3D scene with a movable object")
    sv.add_argument("scene", help="scene bundle folder (holding scene.toml) or the .toml file")
    sv.add_argument("--host", default="127.0.0.1", help="address to listen on (default 127.0.0.1: this machine only)")
    sv.add_argument("--port", type=int, default=8080, help="port (default 8080)")
    sv.add_argument("--cache", metavar="DIR", help="prepare cache folder (default SCENE/.sunlit)")
    sv.add_argument("--out", metavar="DIR", help="a sunlit run/estimate output folder whose estimates are plotted "
                    "(else the viewer estimates the sequence in the background); with --live, the folder the live "
                    "run writes, as sunlit run --live does (the scene's [estimation] and [composite] as they are)")
    sv.add_argument("--quiet", action="store_true", help="no progress bars")
    _add_live_flags(sv)
    sv.set_defaults(func=cmd_view)


def _check_ray_head(address: str) -> None:
    """A ``HOST:PORT`` that nothing answers on is bad input, said at once (``ray.init`` waits minutes)."""
    import socket

    host, _, port = address.removeprefix("ray://").rpartition(":")
    if not host or not port.isdigit():
        if address != "auto":
            raise InputError(None, "--ray", f"{address!r}: give the head's HOST:PORT (or auto)")
        return
    try:
        socket.create_connection((host, int(port)), timeout=RAY_CONNECT_S).close()
    except OSError as exc:
        raise InputError(None, "--ray", f"no Ray head answers at {address} ({exc}): start one with "
                         "ray start --head, or leave --ray out for a local Ray") from None


def _add_batch(sub: argparse._SubParsersAction) -> None:
    sb = sub.add_parser("batch", help="many scenes and long sequences: each job prepared once, its frames cut into "
                        "chunks run in parallel on Ray, the outputs merged in order (SPEC §16)")
    sb.add_argument("jobs", metavar="JOBS.toml", help="[[job]] tables: scene, name, frames = \"A:B\", chunk_frames")
    sb.add_argument("--out", required=True, metavar="DIR", help="output folder: DIR/NAME/ per job, DIR/batch.json")
    sb.add_argument("--workers", type=int, help="CPUs of the local Ray (default: all of this machine's), and the "
                    "workers a job without chunk_frames is cut for: with --ray, give the cluster's CPUs")
    sb.add_argument("--ray", metavar="ADDRESS", help="join a running Ray cluster at ADDRESS instead")
    sb.add_argument("--dry-run", action="store_true", help="print the plan (jobs, chunks, frames) and stop")
    sb.add_argument("--quiet", action="store_true", help="no progress")
    sb.set_defaults(func=cmd_batch)


def _add_init(sub: argparse._SubParsersAction) -> None:
    si = sub.add_parser("init", help="write a commented scene.toml from the files in DIR (mesh, HDR panorama, "
                        "frames or a video, masks) and say what is still missing")
    si.add_argument("dir", help="the folder holding the files")
    si.add_argument("--mesh", metavar="FILE", help="the site's mesh (default: the largest mesh file in DIR)")
    si.add_argument("--panorama", metavar="FILE", help="the HDR panorama (default: the 2:1 EXR/HDR in DIR)")
    si.add_argument("--video", metavar="FILE", help="the camera's video (default: stills, else a video in DIR)")
    si.add_argument("--latitude", type=float, help="degrees north (default: the frames' EXIF GPS)")
    si.add_argument("--longitude", type=float, help="degrees east (default: the frames' EXIF GPS)")
    si.add_argument("--elevation-m", type=float, help="metres above sea level")
    si.add_argument("--timezone", help="IANA time zone of naive times, e.g. Europe/Copenhagen")
    si.add_argument("--envmap-position", type=_vector, metavar="X,Y,Z", help="where the panorama was taken, ENU m")
    si.add_argument("--captured-at", metavar="TIME", help="when the panorama was taken (ISO 8601)")
    si.add_argument("--heading", type=_heading, metavar="DEG|auto", help="azimuth of the panorama's centre column, "
                    "degrees clockwise from north; auto: prepare finds it from the capture's shadows (the default, "
                    "marked TODO)")
    si.add_argument("--camera-position", type=_vector, metavar="X,Y,Z", help="the camera's position, ENU m")
    si.add_argument("--look-at", type=_vector, metavar="X,Y,Z", help="a point the camera looks at, ENU m")
    si.add_argument("--fov-deg", type=float, help="horizontal field of view (default: EXIF FocalLengthIn35mmFilm)")
    si.add_argument("--start", metavar="TIME", help="a video's first frame time (default: its creation_time)")
    si.add_argument("--interval-s", type=float, help="seconds between a video's frames (default: 1 / its rate)")
    si.add_argument("--force", action="store_true", help="replace an existing scene.toml")
    si.set_defaults(func=cmd_init)


def _add_live_flags(s: argparse.ArgumentParser) -> None:
    s.add_argument("--live", metavar="URL", help="read a stream instead of the bundle's frames: anything FFmpeg "
                   "opens (rtsp://, http://, tcp://, udp://, a device, a file at its own pace); rows are appended as "
                   "frames come, the composites go to DIR/segments/NNNNNN.mp4 and DIR/latest.jpg")
    s.add_argument("--clock", default="wall", choices=("wall", "stream"), help="--live: a frame's time is when it "
                   "arrived (wall), or --start + --speed x its stream time (stream)")
    s.add_argument("--start", metavar="ISO", help="--live --clock stream: the first frame's time (default the "
                   "scene's first frame's)")
    s.add_argument("--speed", type=float, default=1.0, help="--live --clock stream: scene seconds per stream second")
    s.add_argument("--duration", type=float, metavar="SECONDS", help="--live: stop after this many seconds (exit 0; "
                   "default: until Ctrl-C or a file's end)")
    s.add_argument("--segment-seconds", type=float, default=60.0, help="--live: length of each MP4 segment")
    s.add_argument("--give-up", type=float, default=30.0, metavar="SECONDS", help="--live: a URL that gives no "
                   "frame for this long from the start is an error (a stream that drops later is reopened until "
                   "--duration ends)")


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="sunlit", description="Keep an outdoor scene's lighting up to date "
                                "from a camera and light virtual objects with it.")
    p.add_argument("--version", action="version", version=f"sunlit {__version__}")
    sub = p.add_subparsers(dest="command", required=True, metavar="COMMAND")

    sp = sub.add_parser("prepare", help="offline stage: maps, sun irradiance, albedo, transfer cache")
    sp.add_argument("scene", help="scene bundle folder (holding scene.toml) or the .toml file")
    sp.add_argument("--cache", metavar="DIR", help="cache folder (default SCENE/.sunlit)")
    sp.add_argument("--force", action="store_true", help="recompute even when the cache is current")
    sp.add_argument("--no-report", action="store_true", help="skip the PNG report")
    sp.add_argument("--quiet", action="store_true", help="no progress bars")
    sp.set_defaults(func=cmd_prepare)

    for name, text, func in (("estimate", "online stage: Pa and Pd per frame (estimates.csv, .jsonl, .png)",
                              cmd_estimate),
                             ("run", "estimate, re-light, shade and composite the [[objects]] into every frame "
                              "(composite.mp4 and the estimate files)", cmd_run),
                             ("eval", "metrics against the bundle's truth.json (eval.json); estimates first "
                              "when DIR has none", cmd_eval)):
        s = sub.add_parser(name, help=text)
        s.add_argument("scene", help="scene bundle folder (holding scene.toml) or the .toml file")
        s.add_argument("--out", required=True, metavar="DIR", help="output folder")
        s.add_argument("--cache", metavar="DIR", help="prepare cache folder (default SCENE/.sunlit)")
        s.add_argument("--albedo", metavar="EXR", help="camera albedo map to use instead of the recovered one "
                       "(e.g. a fixture's truth/camera_albedo.exr)")
        add_cli_flags(s, EstimationOptions, "estimation")     # --model, --filter, --filter-strength
        if name in ("run", "eval"):
            add_cli_flags(s, CompositeOptions, "composite")   # --grain
        s.add_argument("--quiet", action="store_true", help="no progress bars")
        if name in ("estimate", "run"):
            s.add_argument("--resume", action="store_true", help="keep the frames already in DIR and go on")
        if name == "run":
            s.add_argument("--save-frames", action="store_true", help="also write DIR/composite/NNNN.png")
            _add_live_flags(s)
        s.set_defaults(func=func)
    _add_view(sub)

    _add_calibrate(sub)
    _add_hdr(sub)
    _add_export(sub)
    _add_batch(sub)
    _add_init(sub)

    sd = sub.add_parser("demo", help="prepare and run the bundled sample scene end to end (statue composited into "
                        "a Mitsuba time-lapse) and say where the video, CSV and plots are")
    sd.add_argument("--out", default="sunlit-demo", metavar="DIR", help="output folder (default sunlit-demo)")
    sd.add_argument("--force", action="store_true", help="prepare again even when DIR/prepared is current")
    sd.add_argument("--quiet", action="store_true", help="no progress bars")
    sd.set_defaults(func=cmd_demo)

    sb = sub.add_parser("bench", help="speed benchmarks (median of repeats)")
    sb.add_argument("stage", choices=("prepare", "estimate", "run", "export", "live", "batch"), help="prepare: the "
                    "offline stage on a synthetic site; estimate: per-frame estimation at 640x480; run: the whole "
                    "per-frame loop on the courtyard; export: sunlit export (all formats) against sunlit run, 640x480; "
                    "live: sunlit run --live on a loopback stream against a plain transcode of it (default "
                    "1920x1080); batch: a long sequence by sunlit run against sunlit batch (default 360 frames, "
                    "640x480, 2 workers)")
    sb.add_argument("--repeats", type=int, default=3, help="repeats of the timed runs (median reported)")
    sb.add_argument("--out", metavar="FILE", help="write the results as JSON")
    sb.add_argument("--small", action="store_true", help="a quick, small configuration (for smoke tests)")
    sb.add_argument("--no-path-tracer", action="store_true", help="bench run: skip the Mitsuba comparison")
    sb.add_argument("--size", metavar="WxH", help="bench run, live, batch: the frame size (default 640x480, live 1920x1080; "
                    "another aspect is a centred crop of the courtyard's 4:3 frames at width W)")
    sb.add_argument("--triangles", metavar="N", help="bench run: split the site's mesh into about N triangles (the "
                    "same surfaces; 1e6 is a photogrammetry-sized site)")
    sb.add_argument("--seconds", type=float, default=30.0, help="bench live: seconds of stream (default 30)")
    sb.add_argument("--fps", type=float, default=30.0, help="bench live: the stream's frame rate (default 30)")
    sb.add_argument("--keep", metavar="DIR", help="bench live, batch: keep the resampled courtyard and its prepared "
                    "cache here and reuse them (set-up at 1080p takes minutes)")
    sb.add_argument("--frames", type=int, default=360, help="bench batch: the sequence's frames (default 360)")
    sb.add_argument("--workers", type=int, default=2, help="bench batch: sunlit batch --workers (default 2)")
    sb.set_defaults(func=cmd_bench)
    return p


def attach_negative_values(argv: list[str]) -> list[str]:
    """``--flag -1,-6,1.6`` as ``--flag=-1,-6,1.6``, for every flag of every subcommand.

    argparse reads a word that starts with a minus as an option unless it is one plain
    negative number (:data:`PLAIN_NEGATIVE`), so a vector flag's value with a negative first
    coordinate was "expected one argument". Only such words are joined to the long flag before
    them: none names an option, and each was an error before, so no command line that parsed
    then means anything else now. Words after ``--`` are left as they are.
    """
    out: list[str] = []
    for i, word in enumerate(argv):
        if word == "--":
            return out + list(argv[i:])
        before = out[-1] if out else ""
        if (before.startswith("--") and "=" not in before
                and NEGATIVE_VALUE.fullmatch(word) and not PLAIN_NEGATIVE.fullmatch(word)):
            out[-1] = f"{before}={word}"
        else:
            out.append(word)
    return out


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    """The command line (``sys.argv[1:]`` by default) parsed, negative vector values accepted."""
    return build_parser().parse_args(attach_negative_values(sys.argv[1:] if argv is None else list(argv)))


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    single_threaded_blas()
    try:
        return int(args.func(args) or 0)
    except InputError as exc:
        print(f"sunlit: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("sunlit: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:           # `sunlit ... | head`: the reader left; not an error of ours
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 0


if __name__ == "__main__":
    sys.exit(main())
