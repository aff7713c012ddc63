"""The ``toolkit export`` command: ``export mesh``, ``export points`` and ``export cameras``.

Every argument and the output's extension are checked before any work; the file is written
atomically at the end, so an error leaves nothing behind. Bad input raises
:class:`toolkit.errors.ToolkitError` (the CLI prints ``error: <message>`` and exits 2).
"""

from __future__ import annotations

import math
import time
from pathlib import Path

from .errors import ToolkitError

__all__ = ["register", "scene_box", "mesh_command", "points_command", "cameras_command"]

MAX_RESOLUTION = 2048


def _box_arg(text) -> list:
    """``x0,y0,z0,x1,y1,z1`` (or the six numbers as separate items) from the command line, or a
    :class:`ToolkitError` naming ``--aabb``.

    Example:
        >>> _box_arg("-1,-1,0,1,1,2"), _box_arg(["-1", "-1", "0", "1", "1", "2"]) == _box_arg("-1,-1,0,1,1,2")
        ([-1.0, -1.0, 0.0, 1.0, 1.0, 2.0], True)
    """
    if not isinstance(text, str):
        text = ",".join(str(v) for v in text)
    try:
        vals = [float(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise ToolkitError(f"--aabb must be 6 comma-separated numbers x0,y0,z0,x1,y1,z1, got {text!r}") from None
    if len(vals) != 6 or not all(math.isfinite(v) for v in vals) or any(vals[i + 3] <= vals[i] for i in range(3)):
        raise ToolkitError(f"--aabb must be 6 finite numbers x0,y0,z0,x1,y1,z1 with x1>x0, y1>y0, z1>z0, got {text!r}")
    return vals


def _check_out(out: str, formats) -> None:
    ext = Path(out).suffix.lower()
    if ext not in formats:
        raise ToolkitError(f"--out {out!r}: the extension picks the format, one of {', '.join(formats)}")
    if Path(out).is_dir():
        raise ToolkitError(f"--out {out!r} is a folder; give a file name")


def scene_box(aabb_arg, checkpoint: dict) -> list:
    """The box to export: ``--aabb`` if given, else the checkpoint's ``scene["aabb"]``, else its
    ``config["aabb"]``, else a :class:`ToolkitError` asking for ``--aabb``.

    Example:
        >>> scene_box(None, {"scene": {"aabb": None}, "config": {"aabb": [-1, -1, -1, 1, 1, 1]}})
        [-1.0, -1.0, -1.0, 1.0, 1.0, 1.0]
        >>> scene_box("0,0,0,1,2,3", {"scene": {"aabb": [-1, -1, -1, 1, 1, 1]}, "config": {}})
        [0.0, 0.0, 0.0, 1.0, 2.0, 3.0]
    """
    if aabb_arg is not None:
        return _box_arg(aabb_arg)
    for source in (checkpoint.get("scene") or {}, checkpoint.get("config") or {}):
        box = source.get("aabb")
        if box is not None:
            return _box_arg(",".join(str(float(v)) for v in box))
    raise ToolkitError("the checkpoint records no scene box; pass --aabb x0,y0,z0,x1,y1,z1 (world units)")


def _parser():
    import argparse

    p = argparse.ArgumentParser(prog="toolkit")
    register(p.add_subparsers(dest="command"))
    return p


def mesh_command(args) -> int:
    """``toolkit export mesh CKPT --out mesh.ply``: marching cubes of the checkpoint's density.

    Example:
        >>> mesh_command(_parser().parse_args(["export", "mesh", "c.pt", "--out", "m.txt"]))
        Traceback (most recent call last):
        ...
        toolkit.errors.ToolkitError: --out 'm.txt': the extension picks the format, one of .ply, .obj, .stl, .vtk, .glb
    """
    from .export import MESH_FORMATS

    _check_out(args.out, MESH_FORMATS)
    if not 2 <= args.resolution <= MAX_RESOLUTION:
        raise ToolkitError(f"--resolution must be between 2 and {MAX_RESOLUTION}, got {args.resolution}")
    if args.level is not None and not (math.isfinite(args.level) and args.level > 0):
        raise ToolkitError(f"--level must be a positive density, got {args.level}")
    if args.keep is not None and args.keep < 1:
        raise ToolkitError(f"--keep must be at least 1, got {args.keep}")
    if args.target_faces is not None and args.target_faces < 4:
        raise ToolkitError(f"--target-faces must be at least 4, got {args.target_faces}")
    if args.chunk < 1:
        raise ToolkitError(f"--chunk must be positive, got {args.chunk}")
    box_arg = _box_arg(args.aabb) if args.aabb is not None else None

    from .export import extract_mesh, save_mesh
    from .pipelines.render import model_from_checkpoint

    model, ckpt = model_from_checkpoint(args.checkpoint)
    box = scene_box(box_arg, ckpt)
    colours = not args.no_colors and Path(args.out).suffix.lower() in (".ply", ".vtk", ".glb")
    t0 = time.perf_counter()
    mesh = extract_mesh(model.density, box, args.resolution, args.level, chunk=args.chunk, keep=args.keep,
                        target_faces=args.target_faces, color_model=model if colours else None)
    save_mesh(mesh, args.out)
    level, voxel = float(mesh.field_data["level"][0]), float(mesh.field_data["voxel"][0])
    print(f"mesh: {mesh.n_points} vertices, {mesh.n_cells} triangles at density {level:.4g} (voxel {voxel:.4g}, "
          f"box {','.join(f'{v:g}' for v in box)}) in {time.perf_counter() - t0:.1f} s -> {args.out}")
    return 0


def points_command(args) -> int:
    """``toolkit export points CKPT --out points.ply``: one coloured point per opaque training pixel.

    Example:
        >>> points_command(_parser().parse_args(["export", "points", "c.pt", "--out", "p.ply", "--acc-thresh", "2"]))
        Traceback (most recent call last):
        ...
        toolkit.errors.ToolkitError: --acc-thresh must be in [0, 1], got 2.0
    """
    _check_out(args.out, (".ply", ".vtk"))
    if not 0.0 <= args.acc_thresh <= 1.0:
        raise ToolkitError(f"--acc-thresh must be in [0, 1], got {args.acc_thresh}")
    if args.max_points is not None and args.max_points < 1:
        raise ToolkitError(f"--max-points must be at least 1, got {args.max_points}")
    if args.chunk < 1:
        raise ToolkitError(f"--chunk must be positive, got {args.chunk}")

    from .cameras import Cameras
    from .export import extract_points, save_mesh
    from .pipelines.render import model_from_checkpoint

    model, ckpt = model_from_checkpoint(args.checkpoint)
    scene = ckpt["scene"]
    try:
        cams = Cameras.from_K(scene["K"], scene["train_c2ws"], int(scene["height"]), int(scene["width"]))
        near, far = float(scene["near"]), float(scene["far"])
    except (KeyError, TypeError, ValueError) as e:
        raise ToolkitError(f"{args.checkpoint}: its scene record lacks the training cameras ({e})") from None
    t0 = time.perf_counter()
    cloud = extract_points(model, cams, near, far, args.acc_thresh, args.max_points, chunk=args.chunk, seed=args.seed)
    if cloud.n_points == 0:
        raise ToolkitError(f"no pixel has opacity >= {args.acc_thresh}; lower --acc-thresh")
    save_mesh(cloud, args.out)
    print(f"points: {cloud.n_points} from {len(cams)} training views (opacity >= {args.acc_thresh}) in "
          f"{time.perf_counter() - t0:.1f} s -> {args.out}")
    return 0


def _cameras_source(path: str, split: str, with_images: bool):
    """``(c2ws, K, H, W, images or None, aabb or None, dataset file or None)`` from a dataset or a checkpoint."""
    from .data import load_dataset

    p = Path(path)
    if not p.exists():
        raise ToolkitError(f"no such dataset or checkpoint: {path}")
    if p.is_dir() or p.suffix.lower() == ".npz":
        ds = load_dataset(path)
        sp = ds.split(split)
        images = sp.images if with_images else None
        return sp.cameras.c2w, sp.cameras.K[0], sp.cameras.height, sp.cameras.width, images, ds.aabb, path
    from .checkpoints import load_checkpoint

    ckpt = load_checkpoint(path)
    scene = ckpt.get("scene")
    if not isinstance(scene, dict) or "train_c2ws" not in scene:
        raise ToolkitError(f"{path} records no training cameras")
    if split != "train":
        raise ToolkitError(f"a checkpoint records its training cameras only; --split {split} needs the dataset")
    images = None
    data = scene.get("data")
    if with_images and data and Path(data).exists():
        try:
            train = load_dataset(data).split("train")
            if train.images is not None and len(train) == len(scene["train_c2ws"]):
                images = train.images
        except ToolkitError:
            images = None  # the dataset moved or changed: cameras without pictures
    box = scene.get("aabb")
    if box is None:
        box = (ckpt.get("config") or {}).get("aabb")
    return scene["train_c2ws"], scene["K"], int(scene["height"]), int(scene["width"]), images, box, data


def cameras_command(args) -> int:
    """``toolkit export cameras DATA_OR_CKPT --out cameras.glb``: frustums, images, box and tag.

    Example:
        >>> cameras_command(_parser().parse_args(["export", "cameras", "no/such.npz", "--out", "c.glb"]))
        Traceback (most recent call last):
        ...
        toolkit.errors.ToolkitError: no such dataset or checkpoint: no/such.npz
    """
    import json
    import os

    import numpy as np

    from .export import SCENE_FORMATS

    _check_out(args.out, SCENE_FORMATS)
    if args.tag_size is not None and not (math.isfinite(args.tag_size) and args.tag_size > 0):
        raise ToolkitError(f"--tag-size must be a positive length, got {args.tag_size}")
    if args.max_cameras < 1:
        raise ToolkitError(f"--max-cameras must be at least 1, got {args.max_cameras}")
    box_arg = _box_arg(args.aabb) if args.aabb is not None else None

    from .export import camera_scene, save_scene

    c2ws, K, H, W, images, box, data = _cameras_source(args.data, args.split, not args.no_images)
    if box_arg is not None:
        box = box_arg
    tag_size = args.tag_size
    if tag_size is None and data and os.path.isfile(str(data)):
        from .calibration.commands import report_path_for

        rpath = report_path_for(str(data))
        if os.path.isfile(rpath):
            try:
                with open(rpath) as f:
                    tag_size = float(json.load(f)["tag"]["size_m"])
            except (OSError, KeyError, ValueError, TypeError):
                tag_size = None
    n = len(c2ws)
    idx = np.linspace(0, n - 1, min(n, args.max_cameras)).round().astype(int)
    c2w = np.asarray(c2ws, dtype=np.float64)[idx]
    imgs = None if images is None else np.asarray(images)[idx]
    pl = camera_scene(c2w, np.asarray(K, dtype=np.float64), H, W, images=imgs, aabb=box, tag_size=tag_size)
    try:
        save_scene(pl, args.out)
    finally:
        pl.close()
    extras = [s for s, on in (("images", imgs is not None), ("box", box is not None), (f"tag {tag_size:g}" if tag_size else "tag", bool(tag_size))) if on]
    print(f"cameras: {len(idx)} of {n} frustums{' with ' + ', '.join(extras) if extras else ''} -> {args.out}")
    return 0


def register(subparsers) -> None:
    """Add ``export`` (``mesh``, ``points``, ``cameras``) to an argparse subparsers object.

    Example:
        >>> args = _parser().parse_args(["export", "mesh", "run/checkpoint.pt", "--out", "m.ply", "--aabb=-1,-1,-1,1,1,1"])
        >>> args.what, args.resolution, args.aabb
        ('mesh', 256, ['-1,-1,-1,1,1,1'])
        >>> _parser().parse_args(["export", "cameras", "d.npz", "--out", "c.glb", "--aabb", "-1", "-1", "0", "1", "1", "2"]).aabb
        ['-1', '-1', '0', '1', '1', '2']
    """
    p = subparsers.add_parser("export", help="meshes, point clouds and camera scenes for other 3D tools",
                              description="Take a result out: a mesh of a checkpoint's density (marching cubes), a "
                                          "coloured point cloud of its training views, or its cameras as a 3D scene.")
    sub = p.add_subparsers(dest="what", metavar="WHAT")
    sub.required = True

    m = sub.add_parser("mesh", help="marching-cubes mesh of a checkpoint's density (.ply .obj .stl .vtk .glb)",
                       description="Sample the density on a grid over the scene box and extract the surface at one "
                                   "density. The default level is ln(2)/voxel: the density at which one voxel is half "
                                   "opaque. Vertex colours (PLY, VTK, GLB) are what the model renders looking at each "
                                   "vertex along minus its normal.")
    m.add_argument("checkpoint")
    m.add_argument("--out", required=True, help="mesh file: .ply, .obj, .stl, .vtk or .glb")
    m.add_argument("--resolution", type=int, default=256, help="samples along the box's longest side (default 256)")
    m.add_argument("--level", type=float, help="surface density (default ln(2)/voxel: one voxel half opaque)")
    m.add_argument("--keep", type=int, help="keep the N largest connected pieces (default: all)")
    m.add_argument("--target-faces", type=int, help="decimate to about N triangles")
    m.add_argument("--aabb", nargs="+", metavar="X", help="the box, --aabb x0 y0 z0 x1 y1 z1 or --aabb=x0,y0,z0,x1,y1,z1 "
                   "(default: the checkpoint's scene box)")
    m.add_argument("--chunk", type=int, default=262144, help="density queries per forward pass (memory)")
    m.add_argument("--no-colors", action="store_true", help="no vertex colours")
    m.set_defaults(func=mesh_command)

    q = sub.add_parser("points", help="coloured point cloud of the training views (.ply .vtk)",
                       description="One point per training pixel whose opacity is at least --acc-thresh, at its "
                                   "depth normalised by opacity, with its rendered colour.")
    q.add_argument("checkpoint")
    q.add_argument("--out", required=True, help="point cloud: .ply or .vtk")
    q.add_argument("--acc-thresh", type=float, default=0.5, help="minimum opacity of a pixel (default 0.5)")
    q.add_argument("--max-points", type=int, help="keep a random subset of at most N points")
    q.add_argument("--chunk", type=int, default=8192, help="rays per forward pass (memory)")
    q.add_argument("--seed", type=int, default=0, help="seed of the --max-points subset")
    q.set_defaults(func=points_command)

    c = sub.add_parser("cameras", help="camera frustums, images, scene box and tag as a 3D scene (.glb .ply ...)",
                       description="The cameras of a dataset (.npz or Blender folder) or of a checkpoint's training "
                                   "views. GLB keeps the images as textures; PLY/OBJ/STL get tubes and flat colours.")
    c.add_argument("data", metavar="DATA_OR_CKPT")
    c.add_argument("--out", required=True, help="scene file: .glb, .ply, .obj, .stl or .vtk")
    c.add_argument("--split", default="train", choices=["train", "val", "test"], help="dataset split (default train)")
    c.add_argument("--aabb", nargs="+", metavar="X", help="box to draw, x0 y0 z0 x1 y1 z1 or =x0,y0,z0,x1,y1,z1 "
                   "(default: the dataset's or checkpoint's)")
    c.add_argument("--tag-size", type=float, help="draw the tag, a square of this side at the origin in z=0 "
                                                  "(default: from the capture report beside the dataset)")
    c.add_argument("--max-cameras", type=int, default=100)
    c.add_argument("--no-images", action="store_true", help="frustums without their pictures")
    c.set_defaults(func=cameras_command)
