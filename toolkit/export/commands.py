"""The ``toolkit export`` command: ``export mesh``, ``export points`` and ``export cameras``.

Every argument (the ``type=`` ranges of :mod:`toolkit.arguments`) and the output's extension
(:func:`toolkit.arguments.check_output_file`) are checked before any work; the file is written
atomically at the end, so an error leaves nothing behind. Bad input raises
:class:`toolkit.errors.ToolkitError` (the CLI prints ``error: <message>`` and exits 2).
"""

from __future__ import annotations

import math
import time
from pathlib import Path

from ..arguments import (check_output_file, int_at_least, int_in_range, parse_floats, positive_float, positive_int,
                         seed_int, unit_float)
from ..errors import ToolkitError
from .formats import MESH_FORMATS, SCENE_FORMATS, save_mesh, save_scene
from .mesh import DEFAULT_VOXEL_OPACITY, box_array, extract_mesh
from .points import extract_points
from .scene import camera_scene

__all__ = ["register", "scene_box", "mesh_command", "points_command", "cameras_command"]

MAX_RESOLUTION = 2048
POINT_FORMATS = (".ply", ".vtk")
# the files a dataset folder is read from: a scene file of another kind may be written inside it
DATASET_READS = (".json", ".npz", ".png", ".jpg", ".jpeg")
DEFAULT_LEVEL = f"-ln({1 - DEFAULT_VOXEL_OPACITY:g})/voxel"  # mesh.default_level, as the help states it


def _box_arg(text) -> list:
    """``x0,y0,z0,x1,y1,z1`` (or the six numbers as separate items) from the command line, or a
    :class:`ToolkitError` naming ``--aabb``.

    Example:
        >>> _box_arg("-1,-1,0,1,1,2"), _box_arg(["-1", "-1", "0", "1", "1", "2"]) == _box_arg("-1,-1,0,1,1,2")
        ([-1.0, -1.0, 0.0, 1.0, 1.0, 2.0], True)
    """
    items = [text] if isinstance(text, str) else [str(v) for v in text]
    numbers = ",".join(part for item in items for part in item.split(",") if part.strip())
    return box_array(parse_floats(numbers, 6, "--aabb"), "--aabb").tolist()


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
            return _box_arg([float(v) for v in box])
    raise ToolkitError("the checkpoint records no scene box; pass --aabb x0,y0,z0,x1,y1,z1 (world units)")


def mesh_command(args) -> int:
    """``toolkit export mesh CKPT --out mesh.ply``: marching cubes of the checkpoint's density.

    Example:
        >>> from toolkit.cli import build_parser
        >>> mesh_command(build_parser().parse_args(["export", "mesh", "c.pt", "--out", "m.txt"]))
        Traceback (most recent call last):
        ...
        toolkit.errors.ToolkitError: --out m.txt: the extension picks the format, one of .ply, .obj, .stl, .vtk, .glb
    """
    check_output_file(args.out, MESH_FORMATS, [args.checkpoint], picks_format=True)
    box_arg = _box_arg(args.aabb) if args.aabb is not None else None

    from ..pipelines.render import model_from_checkpoint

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
        >>> from toolkit.cli import build_parser
        >>> points_command(build_parser().parse_args(["export", "points", "c.pt", "--out", "p.obj"]))
        Traceback (most recent call last):
        ...
        toolkit.errors.ToolkitError: --out p.obj: the extension picks the format, one of .ply, .vtk
    """
    check_output_file(args.out, POINT_FORMATS, [args.checkpoint], picks_format=True)

    from ..cameras import Cameras
    from ..pipelines.render import model_from_checkpoint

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
    from ..data import load_dataset

    p = Path(path)
    if not p.exists():
        raise ToolkitError(f"no such dataset or checkpoint: {path}")
    if p.is_dir() or p.suffix.lower() == ".npz":
        ds = load_dataset(path)
        sp = ds.split(split)
        images = sp.images if with_images else None
        return sp.cameras.c2w, sp.cameras.K[0], sp.cameras.height, sp.cameras.width, images, ds.aabb, path
    from ..checkpoints import check_scene, load_checkpoint

    ckpt = load_checkpoint(path)
    scene = ckpt.get("scene")
    if not isinstance(scene, dict) or "train_c2ws" not in scene:
        raise ToolkitError(f"{path} records no training cameras")
    check_scene(scene, path)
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


def _report_tag_size(data):
    """The tag's side from the capture report beside the dataset file ``data``, or None."""
    import json
    import os

    if not data or not os.path.isfile(str(data)):
        return None
    from ..calibration.commands import report_path_for

    rpath = report_path_for(str(data))
    if not os.path.isfile(rpath):
        return None
    try:
        with open(rpath) as f:
            return float(json.load(f)["tag"]["size_m"])
    except (OSError, KeyError, ValueError, TypeError):
        return None


def cameras_command(args) -> int:
    """``toolkit export cameras DATA_OR_CKPT --out cameras.glb``: frustums, images, box and tag.

    Example:
        >>> from toolkit.cli import build_parser
        >>> cameras_command(build_parser().parse_args(["export", "cameras", "no/such.npz", "--out", "c.glb"]))
        Traceback (most recent call last):
        ...
        toolkit.errors.ToolkitError: no such dataset or checkpoint: no/such.npz
    """
    import numpy as np

    check_output_file(args.out, SCENE_FORMATS, [args.data], reads=DATASET_READS, picks_format=True)
    box_arg = _box_arg(args.aabb) if args.aabb is not None else None

    c2ws, K, H, W, images, box, data = _cameras_source(args.data, args.split, not args.no_images)
    if box_arg is not None:
        box = box_arg
    tag_size = args.tag_size if args.tag_size is not None else _report_tag_size(data)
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


def _add_mesh(sub) -> None:
    m = sub.add_parser("mesh", help="marching-cubes mesh of a checkpoint's density (.ply .obj .stl .vtk .glb)",
                       description="Sample the density on a grid over the scene box and extract the surface at one "
                                   f"density. The default level is {DEFAULT_LEVEL} (about "
                                   f"{-math.log1p(-DEFAULT_VOXEL_OPACITY):.3g}/voxel): the density at which one voxel "
                                   f"of the grid has opacity {DEFAULT_VOXEL_OPACITY:g}, absorbing that fraction of the "
                                   "light crossing it. Vertex colours (PLY, VTK, GLB) are what the model renders "
                                   "looking at each vertex along minus its normal.")
    m.add_argument("checkpoint")
    m.add_argument("--out", required=True, help="mesh file: .ply, .obj, .stl, .vtk or .glb")
    m.add_argument("--resolution", type=int_in_range(2, MAX_RESOLUTION), default=256,
                   help="samples along the box's longest side (default 256)")
    m.add_argument("--level", type=positive_float, help=f"surface density (default {DEFAULT_LEVEL}: one voxel has "
                                                        f"opacity {DEFAULT_VOXEL_OPACITY:g})")
    m.add_argument("--keep", type=positive_int, help="keep the N largest connected pieces (default: all)")
    m.add_argument("--target-faces", type=int_at_least(4), help="decimate to about N triangles")
    m.add_argument("--aabb", nargs="+", metavar="X", help="the box, --aabb x0 y0 z0 x1 y1 z1 or --aabb=x0,y0,z0,x1,y1,z1 "
                   "(default: the checkpoint's scene box)")
    m.add_argument("--chunk", type=positive_int, default=262144, help="density queries per forward pass (memory)")
    m.add_argument("--no-colors", action="store_true", help="no vertex colours")
    m.set_defaults(func=mesh_command)


def _add_points(sub) -> None:
    q = sub.add_parser("points", help="coloured point cloud of the training views (.ply .vtk)",
                       description="One point per training pixel whose opacity is at least --acc-thresh, at its "
                                   "depth normalised by opacity, with its rendered colour.")
    q.add_argument("checkpoint")
    q.add_argument("--out", required=True, help="point cloud: .ply or .vtk")
    q.add_argument("--acc-thresh", type=unit_float, default=0.5, help="minimum opacity of a pixel (default 0.5)")
    q.add_argument("--max-points", type=positive_int, help="keep a random subset of at most N points")
    q.add_argument("--chunk", type=positive_int, default=8192, help="rays per forward pass (memory)")
    q.add_argument("--seed", type=seed_int, default=0, help="seed of the --max-points subset")
    q.set_defaults(func=points_command)


def _add_cameras(sub) -> None:
    c = sub.add_parser("cameras", help="camera frustums, images, scene box and tag as a 3D scene (.glb .ply ...)",
                       description="The cameras of a dataset (.npz or Blender folder) or of a checkpoint's training "
                                   "views. GLB keeps the images as textures; PLY/OBJ/STL get tubes and flat colours.")
    c.add_argument("data", metavar="DATA_OR_CKPT")
    c.add_argument("--out", required=True, help="scene file: .glb, .ply, .obj, .stl or .vtk")
    c.add_argument("--split", default="train", choices=["train", "val", "test"], help="dataset split (default train)")
    c.add_argument("--aabb", nargs="+", metavar="X", help="box to draw, x0 y0 z0 x1 y1 z1 or =x0,y0,z0,x1,y1,z1 "
                   "(default: the dataset's or checkpoint's)")
    c.add_argument("--tag-size", type=positive_float, help="draw the tag, a square of this side at the origin in z=0 "
                                                           "(default: from the capture report beside the dataset)")
    c.add_argument("--max-cameras", type=positive_int, default=100)
    c.add_argument("--no-images", action="store_true", help="frustums without their pictures")
    c.set_defaults(func=cameras_command)


def register(subparsers) -> None:
    """Add ``export`` (``mesh``, ``points``, ``cameras``) to an argparse subparsers object.

    Example:
        >>> from toolkit.cli import build_parser
        >>> args = build_parser().parse_args(["export", "mesh", "run/checkpoint.pt", "--out", "m.ply", "--aabb=-1,-1,-1,1,1,1"])
        >>> args.what, args.resolution, args.aabb
        ('mesh', 256, ['-1,-1,-1,1,1,1'])
        >>> build_parser().parse_args(["export", "cameras", "d.npz", "--out", "c.glb", "--aabb", "-1", "-1", "0", "1", "1", "2"]).aabb
        ['-1', '-1', '0', '1', '1', '2']
    """
    p = subparsers.add_parser("export", help="meshes, point clouds and camera scenes for other 3D tools",
                              description="Take a result out: a mesh of a checkpoint's density (marching cubes), a "
                                          "coloured point cloud of its training views, or its cameras as a 3D scene.")
    sub = p.add_subparsers(dest="what", metavar="WHAT")
    sub.required = True
    _add_mesh(sub)
    _add_points(sub)
    _add_cameras(sub)
