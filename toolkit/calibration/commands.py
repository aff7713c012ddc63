"""The ``toolkit calibrate``, ``toolkit capture`` and ``toolkit show`` commands.

Each handler takes the parsed ``args`` and returns an exit status; bad input raises
:class:`toolkit.errors.ToolkitError` (the CLI prints ``error: <message>`` and exits 2).
"""

from __future__ import annotations

import json
import os
import time

from ..arguments import (check_output_dir, check_output_file, finite_floats, float_at_most, fraction, int_at_least,
                         nonnegative_float, nonnegative_int, positive_float, positive_int, positive_ints, unit_float)
from ..errors import ToolkitError

__all__ = ["register", "calibrate_command", "capture_command", "show_command", "report_path_for", "refined_camera_path",
           "check_camera"]


def report_path_for(out: str) -> str:
    """The capture report written beside a dataset: ``dataset.npz`` -> ``dataset.report.json``.

    Example:
        >>> report_path_for("out/dataset.npz")
        'out/dataset.report.json'
    """
    root, ext = os.path.splitext(out)
    return (root if ext.lower() == ".npz" else out) + ".report.json"


def check_camera(camera: dict, path) -> dict:
    """Refuse a camera whose intrinsics cannot be right: ``K`` with NaN/inf, non-positive focal
    lengths, a skew (OpenCV's model has none) or a principal point outside ``image_size``; ``dist``
    with NaN/inf; a non-positive size.

    Example:
        >>> import numpy as np
        >>> cam = {"K": np.array([[0.0, 0, 0], [0, 0, 0], [0, 0, 1]]), "dist": np.zeros(5), "image_size": (640, 480)}
        >>> check_camera(cam, "camera.json")
        Traceback (most recent call last):
        ...
        toolkit.errors.ToolkitError: camera 'camera.json': K: focal lengths fx, fy must be positive, got 0, 0
        >>> check_camera(dict(cam, K=np.array([[500.0, 2, 320], [0, 500, 240], [0, 0, 1]])), "camera.json")
        Traceback (most recent call last):
        ...
        toolkit.errors.ToolkitError: camera 'camera.json': K has skew K[0][1] = 2; OpenCV's camera model, which capture uses, has none (calibrate gives 0)
    """
    import numpy as np

    from ..data.npz import check_intrinsics

    name = f"camera {os.fspath(path)!r}"
    w, h = camera["image_size"]
    if not (w > 0 and h > 0):
        raise ToolkitError(f"{name}: image_size must be two positive integers [W, H], got {[w, h]}")
    K = check_intrinsics(camera["K"], w, h, f"{name}: K")
    if K[0, 1] != 0:  # cv2's PnP and undistortion read fx, fy, cx, cy only: a skew would be dropped silently
        raise ToolkitError(f"{name}: K has skew K[0][1] = {K[0, 1]:g}; OpenCV's camera model, which capture "
                           "uses, has none (calibrate gives 0)")
    if not np.isfinite(np.asarray(camera["dist"], dtype=np.float64)).all():
        raise ToolkitError(f"{name}: dist holds NaN or inf values")
    return camera


def _board_arg(path):
    """The ``--board`` layout (``None`` without one); a bad file is a :class:`ToolkitError`."""
    if not path:
        return None
    from .board import load_board

    try:
        return load_board(path)
    except ValueError as exc:
        raise ToolkitError(str(exc)) from None


def calibrate_command(args) -> int:
    """``toolkit calibrate PHOTOS --tag-size M --out camera.json``: detect, calibrate, write camera.json.

    Returns 0; raises :class:`~toolkit.errors.ToolkitError` on bad input (no usable photo, ...).

    Example:
        >>> import tempfile
        >>> from toolkit.cli import build_parser
        >>> d = tempfile.mkdtemp()
        >>> args = build_parser().parse_args(["calibrate", d, "--tag-size", "0.04", "--out", d + "/c.json"])
        >>> calibrate_command(args)
        Traceback (most recent call last):
        ...
        toolkit.errors.ToolkitError: photos: no image files given
    """
    from .calibrate import calibrate_photos, calibrate_video
    from .camera_io import save_camera
    from .photos import IMAGE_EXTENSIONS

    check_output_file(args.out, (".json",), [*args.photos, args.board], reads=IMAGE_EXTENSIONS)
    if args.tag_size is not None and not args.tag_size > 0:
        raise ToolkitError(f"--tag-size must be positive metres, got {args.tag_size}")
    board = _board_arg(args.board)
    if board is None and args.tag_size is None:
        raise ToolkitError("--tag-size is required (or give --board with the layout)")
    video = _video_input(args, [p for p in (args.board, args.out) if p], "calibrate")
    options = dict(tag_size=args.tag_size, dictionary=args.dictionary, board=board, max_side=args.max_side,
                   min_sharpness=args.min_sharpness, fix_k3=not args.free_k3, progress=not args.quiet,
                   infer_layout=not args.separate_tags, model=args.model)
    t0 = time.perf_counter()
    try:
        if video is not None:
            cam = calibrate_video(video, args.frames_dir, max_frames=args.max_frames, **options)
        else:
            cam = calibrate_photos(args.photos, **options)
    except (ValueError, ImportError) as exc:
        raise ToolkitError(str(exc)) from None
    save_camera(args.out, cam)
    if "video" in cam:
        print(_video_line(cam["video"]))
    K = cam["K"]
    print(f"calibrated ({cam['target']}) from {len(cam['photos'])} photo(s) ({len(cam['skipped'])} skipped) in "
          f"{time.perf_counter() - t0:.1f} s: fx={K[0][0]:.2f} fy={K[1][1]:.2f} cx={K[0][2]:.2f} cy={K[1][2]:.2f} "
          f"RMS={cam['rms_px']:.3f} px -> {args.out}")
    std = cam["K_std"]
    print(f"  standard deviations: fx ±{std['fx']:.2f} fy ±{std['fy']:.2f} cx ±{std['cx']:.2f} cy ±{std['cy']:.2f} px "
          f"(focal {100 * cam['focal_rel_std']:.2f} %), distortion ±{[float(f'{v:.2g}') for v in cam['dist_std']]}"
          if cam["focal_rel_std"] is not None else "  standard deviations: not available from this fit")
    for s in cam["skipped"]:
        print(f"  skipped {s['file']}: {s['reason']}")
    for w in cam.get("warnings", []):
        print(f"  warning: {w}")
    sel = cam.get("model_selection")
    if sel:
        print("  model      RMS px  held-out px    fx       fy       cx       cy     one-to-one over the frame")
        for c in sel["candidates"]:
            K = c["K"]
            print(f"  {c['model']:<9} {c['rms_px']:7.3f} {c['held_out_px']:10.3f}  {K[0][0]:8.1f} {K[1][1]:8.1f} "
                  f"{K[0][2]:8.1f} {K[1][2]:8.1f}   {'yes' if c['covers_frame'] else 'no (to %.0f px)' % c['valid_radius_px']}")
        print(f"  chosen: {sel['reason']}")
    print(f"  distortion model {cam['distortion_model']} {[round(v, 4) for v in cam['dist']]}, valid up to "
          f"{cam['valid_radius_px']:.0f} px from the principal point (frame corners at {cam['frame_radius_px']:.0f} px)")
    if cam["rms_px"] > 1.0:
        print("  warning: RMS above 1 px: check for blurry photos or a wrong --tag-size/--board")
    return 0


def refined_camera_path(out: str) -> str:
    """The refined camera ``toolkit capture --refine-intrinsics`` writes beside the dataset:
    ``camera_refined.json`` in ``out``'s folder.

    Example:
        >>> refined_camera_path("out/dataset.npz")
        'out/camera_refined.json'
    """
    return os.path.join(os.path.dirname(out), "camera_refined.json")


def _refined_camera_path(args, inputs, rpath):
    """Where ``--refine-intrinsics`` writes the refined camera (None without it); its flags checked."""
    if not args.refine_intrinsics:
        if args.calibration_photos:
            raise ToolkitError("--calibration-photos is only used with --refine-intrinsics")
        return None
    if not args.calibration_photos:
        raise ToolkitError("--refine-intrinsics needs --calibration-photos DIR (the photos camera.json was "
                           "calibrated from)")
    if not os.path.exists(args.calibration_photos):
        raise ToolkitError(f"--calibration-photos {args.calibration_photos!r}: no such file or folder")
    cpath = refined_camera_path(args.out)
    check_output_file(cpath, (".json",), [*inputs, args.out, rpath], name="the refined camera")
    return cpath


def _print_refined(entry: dict, cpath: str) -> None:
    """Write the refined camera and say what changed (K before and after, with their std)."""
    from .camera_io import save_camera

    save_camera(cpath, entry["camera"])
    for name, K, std in (("before", entry["K_before"], entry["K_std_before"] or {}), ("refined", entry["K"], entry["K_std"])):
        sd = {k: f" ±{std[k]:.1f}" if k in std else "" for k in ("fx", "fy", "cx", "cy")}
        print(f"  intrinsics {name}: fx {K[0][0]:.1f}{sd['fx']} fy {K[1][1]:.1f}{sd['fy']} cx {K[0][2]:.1f}{sd['cx']} "
              f"cy {K[1][2]:.1f}{sd['cy']} px")
    print(f"  refined over {entry['calibration_views']} calibration and {entry['object_views']} object view(s): "
          f"focal {100 * entry['focal_change']:+.2f} %, object tags' RMS {entry['object_tag_rms_before_px']:.2f} -> "
          f"{entry['object_tag_rms_after_px']:.2f} px, calibration RMS {entry['rms_calibration_px']:.3f} px, "
          f"{entry['n_frames_before']} -> {entry['n_frames_after']} frames -> {cpath}")


def capture_command(args) -> int:
    """``toolkit capture PHOTOS --camera camera.json --tag-id 0 --tag-size M --width 200 --out dataset.npz``:
    poses, undistortion, packaging; writes the npz and ``<out>.report.json``.

    Example:
        >>> from toolkit.cli import build_parser
        >>> args = build_parser().parse_args(["capture", ".", "--camera", "/nonexistent.json", "--tag-size", "0.06",
        ...                                   "--out", "d.npz"])
        >>> capture_command(args)
        Traceback (most recent call last):
        ...
        toolkit.errors.ToolkitError: camera '/nonexistent.json' could not be read: No such file or directory
    """
    from .camera_io import load_camera
    from .capture import ImageSettings, PoseSettings, SplitSettings, TagSettings, capture_with_settings, \
        save_dataset, save_report
    from .photos import IMAGE_EXTENSIONS

    inputs = [*args.photos, args.camera, *([args.board] if args.board else []),
              *([args.calibration_photos] if args.calibration_photos else [])]
    check_output_file(args.out, (".npz",), inputs, reads=IMAGE_EXTENSIONS)
    rpath = args.report or report_path_for(args.out)
    check_output_file(rpath, (".json",), [*inputs, args.out], name="--report", reads=IMAGE_EXTENSIONS)
    cpath = _refined_camera_path(args, inputs, rpath)
    video = _video_input(args, [*inputs, args.out, rpath])
    try:
        camera = load_camera(args.camera)
    except ValueError as exc:
        raise ToolkitError(str(exc)) from None
    check_camera(camera, args.camera)
    board = _board_arg(args.board)
    if board is None and args.tag_size is None and args.poses != "sfm":
        raise ToolkitError("give --tag-size (the tag's side in metres), or --board (a sheet's layout), or "
                           "--poses sfm for a capture without a tag")
    center = args.center
    t0 = time.perf_counter()
    try:
        tag = TagSettings(tag_size=args.tag_size, tag_id=args.tag_id, dictionary=args.dictionary, board=board,
                          max_side=args.max_side, min_sharpness=args.min_sharpness, max_error_px=args.max_error,
                          max_error_frac=args.max_error_frac)
        image = ImageSettings(width=args.width, crop_valid=not args.no_crop, alpha=args.alpha,
                              undistort_images=not args.no_undistort)
        split = SplitSettings(val_fraction=args.val_fraction, n_test=args.n_test, center=center,
                              object_radius=args.object_radius, view_fraction=args.view_fraction)
        poses = PoseSettings(source=args.poses, max_size=args.sfm_max_size, camera_model=args.sfm_camera_model)
        groups = dict(tag=tag, image=image, split=split, progress=not args.quiet, poses=poses,
                      calibration_photos=args.calibration_photos if args.refine_intrinsics else None)
        if video is not None:
            from .capture import capture_video

            data, report = capture_video(video, camera, args.frames_dir, max_frames=args.max_frames, **groups)
        else:
            data, report = capture_with_settings(args.photos, camera, **groups)
    except (ValueError, ImportError) as exc:
        raise ToolkitError(str(exc)) from None
    save_dataset(args.out, data)
    save_report(rpath, report)
    if cpath is not None:
        _print_refined(report["refined_intrinsics"], cpath)
    _print_capture(report, args.out, rpath, time.perf_counter() - t0)
    return 0


def _print_capture(report: dict, out: str, rpath: str, seconds: float) -> None:
    """What ``toolkit capture`` prints: the video's frames, the frames used, the box, skips, warnings."""
    if "video" in report:
        print(_video_line(report["video"]))
    cov = report["coverage"]
    print(f"{report['n_frames']} frame(s) used of {report['n_photos']} ({report['n_train']} train, "
          f"{report['n_val']} val, {report['n_test']} test poses), {report['image_size'][0]}x"
          f"{report['image_size'][1]}, focal {report['focal']:.2f}, near {report['near']:.3f} far {report['far']:.3f}, "
          f"azimuth spread {cov['azimuth_spread_deg']:.0f} deg, elevation {cov['elevation_min_deg']:.0f}.."
          f"{cov['elevation_max_deg']:.0f} deg, in {seconds:.1f} s -> {out}, {rpath}")
    b = report["scene_box"]["aabb"]
    print(f"  scene box [{', '.join(f'{v:.3f}' for v in b)}] ({report['scene_box']['method']})")
    if "sfm" in report:
        print(_sfm_summary(report["sfm"]))
    for s in report["skipped"]:
        print(f"  skipped {s['file']}: {s['reason']}")
    for w in report["warnings"]:
        print(f"  warning: {w}")


def _video_line(v: dict) -> str:
    """The printed line of a video input: frames decoded and kept, their size and rotation, where."""
    return (f"video {v['file']}: {v['n_decoded']} frame(s) decoded, the sharpest of every {v['window']} kept: "
            f"{v['n_kept']} frame(s), {v['frame_size'][0]}x{v['frame_size'][1]} (turned {v['rotation_deg']} deg "
            f"counter-clockwise) in {v['seconds']:.1f} s -> {v['frames_dir']}")


def _video_input(args, others, command: str = "capture") -> str | None:
    """The ``command``'s video when its input is one (a regular file with a video extension), with
    ``args.frames_dir`` resolved and checked; None for photos. Refuses a video among other inputs,
    a video that is not a regular file, a missing backend and an unusable frames folder."""
    from ..data.images import check_regular_file
    from .video import VIDEO_EXTENSIONS, check_frames_dir, frames_dir_for, require_av

    named = [p for p in args.photos if os.fspath(p).lower().endswith(VIDEO_EXTENSIONS)]
    if not named:
        if args.frames_dir is not None:
            raise ToolkitError("--frames-dir is for a video input; the inputs are photos")
        return None
    if len(args.photos) > 1:
        raise ToolkitError(f"{command}: give one video alone, or photos (got {len(args.photos)} inputs, "
                           f"video {named[0]!r} among them)")
    video = os.fspath(check_regular_file(named[0], "video"))
    try:
        require_av()
    except ImportError as exc:
        raise ToolkitError(str(exc)) from None
    args.frames_dir = args.frames_dir or frames_dir_for(args.out)
    check_output_dir(args.frames_dir, [video, *others], name="--frames-dir")
    try:
        check_frames_dir(args.frames_dir)
    except ValueError as exc:
        raise ToolkitError(str(exc)) from None
    return video


def _sfm_summary(sfm: dict) -> str:
    """The printed line of a capture's structure-from-motion: registration, error, disagreement."""
    line = (f"  sfm: {sfm['registered']} of {sfm['of']} photos registered ({sfm['camera_model']}, {sfm['matcher']}), "
            f"mean reprojection error {sfm['mean_reprojection_error_px']:.2f} px at {sfm['work_size'][0]}x"
            f"{sfm['work_size'][1]}, {sfm['n_points']} points, " + _sfm_frame_words(sfm["alignment"]))
    check = sfm["tag_vs_sfm"]
    if check["n"]:
        line += (f"; tag vs SfM over {check['n']} frames: rotation median {check['rotation_deg']['median']:.2f} deg "
                 f"(p90 {check['rotation_deg']['p90']:.2f}), position median {1000 * check['position_m']['median']:.1f} mm "
                 f"(p90 {1000 * check['position_m']['p90']:.1f}), {len(check['flagged'])} flagged")
    return line


def _sfm_frame_words(alignment: dict) -> str:
    """How the reconstruction got its world frame, in words."""
    if alignment["method"] == "tagless":
        return f"tagless (no tag found): world from the reconstruction, up from {alignment['up_from']}, {alignment['unit']}"
    return f"aligned by the tag's {alignment['method']}"


def _refined_cameras(checkpoint, ds, split):
    """A pose-refined run's training cameras, moved into the dataset's frame: ``(c2ws, K)`` numpy."""
    from ..camera_opt import align_cameras, align_umeyama
    from ..checkpoints import load_checkpoint

    if split != "train":
        raise ToolkitError("--checkpoint draws the refined training cameras: use it with --split train")
    ckpt = load_checkpoint(checkpoint)
    scene = ckpt.get("scene") if isinstance(ckpt, dict) else None
    if not isinstance(scene, dict) or "refined_c2ws" not in scene:
        raise ToolkitError(f"{checkpoint} is not from a run with --refine-poses (it holds no refined cameras)")
    given = ds.split("train").cameras.c2w.double()
    refined = scene["refined_c2ws"].double()
    if refined.shape != given.shape:
        raise ToolkitError(f"{checkpoint} refined {refined.shape[0]} cameras but the dataset has {given.shape[0]} training cameras")
    # the joint fit fixes the frame only up to a similarity: show the corrections, not that drift
    moved = align_cameras(refined, *align_umeyama(refined[:, :3, 3], given[:, :3, 3]))
    return moved.numpy(), scene["refined_K"][0].double().numpy()


def show_command(args) -> int:
    """``toolkit show DATA --out view.png``: cameras, images, rays and samples (and the tag) in 3D.

    Example:
        >>> from toolkit.cli import build_parser
        >>> args = build_parser().parse_args(["show", "/nonexistent.npz", "--out", "v.png"])
        >>> show_command(args)
        Traceback (most recent call last):
        ...
        toolkit.errors.ToolkitError: ...
    """
    import numpy as np

    from ..viz import dataset_scene, has_display, save_scene_png

    try:
        from ..data import load_dataset
    except ImportError as exc:  # pragma: no cover - the loader is part of the toolkit
        raise ToolkitError(f"the dataset loader is unavailable: {exc}") from None
    if args.split not in ("train", "val", "test"):
        raise ToolkitError(f"--split must be train, val or test, got {args.split!r}")
    if args.rays < 0 or args.points < 1:
        raise ToolkitError("--rays must be >= 0 and --points >= 1")
    w, h = args.window
    interactive = args.interactive and has_display()
    if not interactive and not args.out:
        raise ToolkitError("no display (or no --interactive): give --out view.png")
    if args.out is not None:
        check_output_file(args.out, (".png",), [args.data, report_path_for(args.data)] + ([args.checkpoint] if args.checkpoint else []))
    ds = load_dataset(args.data)
    tag = None
    tag_size = args.tag_size
    rpath = report_path_for(args.data) if os.path.isfile(args.data) else None
    if tag_size is None and rpath and os.path.isfile(rpath):
        try:
            with open(rpath) as f:
                tag_size = float(json.load(f)["tag"]["size_m"])
        except (OSError, KeyError, ValueError, TypeError):
            tag_size = None
    if tag_size:
        from .board import tag_object_points

        tag = tag_object_points(float(tag_size))
    refined = _refined_cameras(args.checkpoint, ds, args.split) if args.checkpoint else None
    extra = {"colors": "gray"} if refined is not None else {}
    pl = dataset_scene(ds, split=args.split, n_rays=args.rays, n_points=args.points, tag_corners=tag,
                       with_images=not args.no_images, off_screen=not interactive, window_size=(w, h), **extra)
    if refined is not None:
        from ..viz import add_frustums

        c2w_given = ds.split(args.split).cameras.c2w.double().numpy()
        centres = c2w_given[:, :3, 3]
        spread = float(np.linalg.norm(centres - centres.mean(0), axis=1).max()) if len(centres) > 1 else 0.0
        add_frustums(pl, refined[0], refined[1], ds.image_size[0], ds.image_size[1], 0.15 * spread if spread > 0 else 1.0)
        pl.add_text("gray: given cameras, red: refined", font_size=10, color="black")
    if interactive:
        image = pl.show(screenshot=bool(args.out))  # the last view's pixels, written atomically below
        if args.out:
            from .._atomic import write_image

            write_image(args.out, np.asarray(image))
    else:
        save_scene_png(args.out, pl)
    if args.out:
        print(f"{len(ds.split(args.split))} {args.split} camera(s) -> {args.out}")
    return 0


def _video_arguments(p) -> None:
    """``--max-frames`` and ``--frames-dir``, the options of a video input."""
    from .video import DEFAULT_MAX_FRAMES

    p.add_argument("--max-frames", type=positive_int, default=DEFAULT_MAX_FRAMES,
                   help=f"video input: keep at most this many frames, the sharpest of each equal window "
                        f"(default {DEFAULT_MAX_FRAMES})")
    p.add_argument("--frames-dir", help="video input: folder the kept frames are written to as JPEGs "
                                        "(default: beside --out, <name>.frames)")


def register(subparsers) -> None:
    """Add the ``calibrate``, ``capture`` and ``show`` subcommands to an argparse ``subparsers``.

    Example:
        >>> import argparse
        >>> p = argparse.ArgumentParser(); register(p.add_subparsers(dest="command"))
        >>> p.parse_args(["calibrate", "photos/", "--tag-size", "0.04", "--out", "c.json"]).tag_size
        0.04
    """
    p = subparsers.add_parser("calibrate", help="camera intrinsics and distortion from photos of ArUco tags",
                              description="Detect ArUco tags in every photo, calibrate (cv2.calibrateCamera) and "
                                          "write K, distortion, RMS and per-photo errors to a camera.json.")
    p.add_argument("photos", nargs="+", help="photo files and/or folders; or one video of the tags "
                                             "(.mp4 .mov .m4v .avi .mkv)")
    p.add_argument("--tag-size", type=positive_float, help="printed tag side in metres (black square, border included)")
    p.add_argument("--out", required=True, help="camera.json to write")
    _video_arguments(p)
    p.add_argument("--dictionary", default="DICT_4X4_50", help="ArUco dictionary (default DICT_4X4_50)")
    p.add_argument("--board", help="JSON layout of a sheet of tags: {markers_x, markers_y, marker_size, "
                                   "separation, first_id} or {tags: {id: [[x,y,z] x4]}} (much more accurate)")
    p.add_argument("--max-side", type=int_at_least(16), default=2000, help="detect on a copy downscaled to this longer side")
    p.add_argument("--min-sharpness", type=nonnegative_float, default=0.1, help="skip photos whose tags are blurrier")
    p.add_argument("--separate-tags", action="store_true",
                   help="without --board, the tags are not on one rigid sheet: do not infer their layout")
    p.add_argument("--free-k3", action="store_true", help="also estimate k3 (wide lenses)")
    p.add_argument("--model", default="auto", choices=["auto", "k1", "k1k2", "k1k2k3", "rational"],
                   help="distortion model; auto: k1k2 (k1k2k3 with --free-k3), refitted and chosen by held-out "
                        "error among k1, k1k2, rational when it folds inside the frame")
    p.add_argument("--quiet", action="store_true")
    p.set_defaults(func=calibrate_command)

    p = subparsers.add_parser("capture", help="object photos beside a tag -> CS180-layout dataset + report",
                              description="Solve each photo's pose from the tag, undistort, resize, split and "
                                          "write the npz dataset and a JSON report.")
    p.add_argument("photos", nargs="+", help="photo files and/or folders, in capture order; or one video "
                                             "(.mp4 .mov .m4v .avi .mkv)")
    p.add_argument("--camera", required=True, help="camera.json from `toolkit calibrate`")
    _video_arguments(p)
    p.add_argument("--tag-id", type=nonnegative_int, default=0)
    p.add_argument("--tag-size", type=positive_float, help="tag side in metres (not needed with --board; "
                                                           "without either, --poses sfm makes a tagless capture)")
    p.add_argument("--board", help="JSON layout of the sheet of tags the object sits on (as for `toolkit calibrate "
                                   "--board`): each photo is posed from every visible tag, the world is the board's frame")
    p.add_argument("--width", type=int_at_least(8), default=200, help="packaged image width (height keeps the aspect)")
    p.add_argument("--out", required=True, help="dataset .npz to write")
    p.add_argument("--report", help="report JSON (default: beside --out, .report.json)")
    p.add_argument("--dictionary", default="DICT_4X4_50")
    p.add_argument("--val-fraction", type=fraction, default=0.1)
    p.add_argument("--n-test", type=nonnegative_int, default=60, help="poses of the test orbit")
    p.add_argument("--alpha", type=unit_float, default=None,
                   help="undistorted view: 0 (default) only pixels with a source in the photo (no black pixel), "
                        "1 every photo pixel where the distortion model holds (black corners)")
    p.add_argument("--no-crop", action="store_true", help="same as --alpha 1 (keep undistortion's black borders)")
    p.add_argument("--no-undistort", action="store_true", help="package the photos with their lens distortion")
    p.add_argument("--center", type=finite_floats(3), default=[0.0, 0.0, 0.0], help="x,y,z (tag frame, metres) the test orbit circles")
    p.add_argument("--object-radius", type=positive_float, help="scene radius for near/far (default 0.75 x camera distance)")
    p.add_argument("--max-error", type=positive_float, default=None,
                   help="tag reprojection RMS floor (px, for photos of 1000+ px; scaled down for smaller ones); "
                        "default: 2 x the calibration's RMS per corner")
    p.add_argument("--max-error-frac", type=positive_float, default=None,
                   help="skip frames whose tag reprojection RMS exceeds max(floor, this x the tag's side in px); "
                        "default: the spread of this capture's errors (median + 5 x 1.4826 x MAD of RMS / side)")
    p.add_argument("--view-fraction", type=float_at_most(1.0), default=0.8,
                   help="share of the cameras that must see a point of the scene box, in (0, 1]")
    p.add_argument("--max-side", type=int_at_least(16), default=2000)
    p.add_argument("--min-sharpness", type=nonnegative_float, default=0.1)
    p.add_argument("--poses", choices=("tag", "sfm"), default="tag",
                   help="tag: each photo posed from the tag (default); sfm: structure-from-motion over every photo "
                        "(pycolmap, pip install -e \".[sfm]\"), its camera refined, aligned to the tag's frame")
    p.add_argument("--sfm-max-size", type=int_at_least(64), default=1024,
                   help="with --poses sfm: the photos' longer side for the features")
    p.add_argument("--sfm-camera-model", choices=("OPENCV", "SIMPLE_RADIAL", "RADIAL"), default="OPENCV",
                   help="with --poses sfm: the shared camera's lens model")
    p.add_argument("--refine-intrinsics", action="store_true",
                   help="refine the focal, principal point and distortion over the calibration photos and the "
                        "object photos' tags in one bundle adjustment (writes camera_refined.json beside --out)")
    p.add_argument("--calibration-photos", help="with --refine-intrinsics: the folder of photos camera.json was "
                                               "calibrated from")
    p.add_argument("--quiet", action="store_true")
    p.set_defaults(func=capture_command)

    p = subparsers.add_parser("show", help="3D view of a dataset's cameras, images, rays and samples",
                              description="Render the camera frustums (with their images), sample rays and points, "
                                          "and the tag, to a PNG (interactive where a display exists).")
    p.add_argument("data", help="a dataset `toolkit train` accepts (.npz or Blender folder)")
    p.add_argument("--out", help="PNG to write (required without a display)")
    p.add_argument("--split", default="train", choices=["train", "val", "test"])
    p.add_argument("--rays", type=nonnegative_int, default=48, help="random rays drawn")
    p.add_argument("--points", type=positive_int, default=12, help="samples drawn along each ray")
    p.add_argument("--tag-size", type=positive_float, help="draw the tag at the origin (read from the capture report if any)")
    p.add_argument("--no-images", action="store_true")
    p.add_argument("--window", type=positive_ints(2), default=[1200, 900], help="width,height of the PNG")
    p.add_argument("--interactive", action="store_true", help="open a window when a display exists")
    p.add_argument("--checkpoint", help="a run trained with --refine-poses on this data: draw its refined cameras beside the given ones")
    p.set_defaults(func=show_command)
