"""The ``toolkit view`` command (and the flags ``toolkit train --viewer`` shares). Importing this
module does not import viser: the command asks for it when it runs."""

from __future__ import annotations

import time
from pathlib import Path

from ..arguments import nonnegative_float, positive_float, positive_int
from ..errors import ToolkitError

__all__ = ["register", "add_server_flags", "require_viser"]


def require_viser():
    """viser, or one line saying how to install it."""
    try:
        import viser
    except ImportError:
        raise ToolkitError("the browser viewer needs viser: pip install 'toolkit[viewer]' (or --export PAGE.html, "
                           "which does not)") from None
    return viser


def add_server_flags(p, prefix: str = "") -> None:
    """``--host`` and ``--port`` (``--viewer-host`` / ``--viewer-port`` with ``prefix="viewer-"``)."""
    p.add_argument(f"--{prefix}host", default="127.0.0.1", help="address to serve on (0.0.0.0: every interface)")
    p.add_argument(f"--{prefix}port", type=int, default=8080, help="port (the next free one if taken)")


def _with_geometry(content, args) -> None:
    from .targets import load_geometry

    for path in args.mesh or []:
        kind, geometry = load_geometry(path)
        if kind == "mesh":
            content.mesh = geometry
        else:
            content.points = geometry
    for path in args.points or []:
        content.points = load_geometry(path)[1]


def _view(args) -> int:
    from .targets import open_target, render_views

    target = open_target(args.target, tag_size=args.tag_size, with_images=not args.no_images)
    _with_geometry(target.content, args)
    if args.export:
        from .static_html import write_scene_html

        target.content.views = render_views(target, args.views)
        page = write_scene_html(args.export, target.content, title=f"toolkit: {Path(args.target).name}")
        print(f"{len(target.content.cameras)} cameras, {len(target.content.views)} rendered views -> {page}")
        return 0
    require_viser()
    from .server import Viewer

    path_file = args.path or (Path(args.target) / "camera_path.json" if Path(args.target).is_dir() and target.checkpoint
                              else Path("camera_path.json"))
    viewer = Viewer(target.content, target.renderer, host=args.host, port=args.port, full_height=args.height,
                    path_file=path_file, title=f"toolkit: {Path(args.target).name}")
    what = "rendering the model" if target.renderer else "cameras only (give a checkpoint to render)"
    from ..pipelines.train_nerf import sigterm_as_interrupt

    try:
        with sigterm_as_interrupt():  # SIGTERM stops it as Ctrl-C does
            print(f"viewer: {viewer.url} ({len(target.content.cameras)} cameras, {what}); Ctrl-C to stop", flush=True)
            _serve(viewer, args.seconds)
    except KeyboardInterrupt:
        pass
    finally:
        viewer.close()
    return 0


def _serve(viewer, seconds) -> None:
    if seconds is None:
        viewer.serve_forever()
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        if viewer.poll() == 0.0:
            time.sleep(0.01)


def register(subparsers) -> None:
    """Add ``view`` to an argparse subparsers object.

    Example:
        >>> import argparse
        >>> sub = argparse.ArgumentParser(prog="toolkit").add_subparsers(dest="command")
        >>> register(sub)
        >>> sorted(sub.choices)
        ['view']
    """
    p = subparsers.add_parser("view", help="look at a dataset, checkpoint or run in the browser (live, or --export a page)",
                              description="Serve an interactive 3D view of TARGET in the browser: its cameras with their "
                              "photos, the scene box, and for a checkpoint the NeRF rendered from the browser's camera "
                              "(coarse while moving, refined when still). Prints the URL; serves until Ctrl-C.")
    p.add_argument("target", help="dataset (.npz or Blender folder), checkpoint (.pt) or run folder")
    add_server_flags(p)
    p.add_argument("--mesh", nargs="+", metavar="FILE", help="meshes or point clouds to show beside the field "
                   "(toolkit export's .ply/.obj)")
    p.add_argument("--points", nargs="+", metavar="FILE", help="point clouds (.ply) to show")
    p.add_argument("--tag-size", type=positive_float, help="draw the tag of this size (m); default from the capture report")
    p.add_argument("--no-images", action="store_true", help="frustums without photos")
    p.add_argument("--height", type=positive_int, help="height of the refined image (default: the cameras')")
    p.add_argument("--path", help="camera path file the Save button writes (default camera_path.json)")
    p.add_argument("--export", metavar="PAGE.html", help="write a static page (no server) and exit")
    p.add_argument("--views", type=positive_int, default=4, help="with --export: rendered views on the page (checkpoints)")
    p.add_argument("--seconds", type=nonnegative_float, help="serve this long, then exit (default: until Ctrl-C)")
    p.set_defaults(func=_view)
