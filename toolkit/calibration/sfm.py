"""Structure-from-motion over a capture's photos with pycolmap (an optional extra:
``pip install -e ".[sfm]"``): SIFT extraction, matching and incremental mapping with one shared
camera whose focal and distortion the bundle adjustment refines (:func:`reconstruct`).

pycolmap reads pixels as stored and ignores the EXIF orientation; the toolkit reads photos upright
(:func:`~toolkit.calibration.photos.read_image`). So the photos are read the toolkit's way, resized
to ``max_size`` and written into a temporary folder that pycolmap reads: every pose and K refers to
the photos as the rest of the toolkit sees them. Poses are camera-to-world in OpenCV axes, in the
reconstruction's own (arbitrary) frame and scale; :mod:`toolkit.calibration.sfm_align` maps them to
the tag's frame.

Example:
    >>> colmap_params("OPENCV", np.array([[100.0, 0, 32], [0, 90, 24], [0, 0, 1]]), np.zeros(5))
    [100.0, 90.0, 32.0, 24.0, 0.0, 0.0, 0.0, 0.0]
"""

from __future__ import annotations

import os
import sys
import tempfile
import time
from dataclasses import dataclass, field

import cv2
import numpy as np

from ..errors import ToolkitError
from .capture_settings import PhotoCamera
from .photos import read_image

__all__ = ["SFM_INSTALL", "CAMERA_MODELS", "SfmReconstruction", "require_pycolmap", "exif_focal_px",
           "colmap_params", "opencv_camera", "reconstruct"]

#: How to install the optional SfM dependency (said by every error about it).
SFM_INSTALL = 'pip install -e ".[sfm]"'

#: The camera models :func:`reconstruct` takes (COLMAP's names) and their OpenCV distortion terms.
CAMERA_MODELS = ("OPENCV", "SIMPLE_RADIAL", "RADIAL")


@dataclass(frozen=True)
class SfmReconstruction:
    """What :func:`reconstruct` found.

    Attributes:
        registered: names of the photos the reconstruction posed, in the order given;
            unregistered: the others.
        c2ws: ``(N, 4, 4)`` float64 camera-to-world (OpenCV axes) of ``registered``, in the
            reconstruction's frame and scale.
        K: ``(3, 3)`` the shared camera's intrinsics at the photos' full (EXIF-rotated) size
            (toolkit convention, pixel centres at +0.5); dist: its OpenCV coefficients (5);
            size: ``(W, H)`` of the photos; camera_model: the COLMAP model fitted.
        points_xyz ``(P, 3)`` float64, points_rgb ``(P, 3)`` uint8, points_track ``(P,)`` int: the
            sparse points and how many photos see each.
        reprojection_error_px: mean reprojection error at the working size ``work_size``.
        seconds: ``{"extract", "match", "map"}`` timings; matcher: the matching used.
    """

    registered: list
    unregistered: list
    c2ws: np.ndarray
    K: np.ndarray
    dist: np.ndarray
    size: tuple
    camera_model: str
    points_xyz: np.ndarray
    points_rgb: np.ndarray
    points_track: np.ndarray
    reprojection_error_px: float
    work_size: tuple
    matcher: str
    seconds: dict = field(default_factory=dict)

    @property
    def camera(self) -> PhotoCamera:
        """The shared camera as a capture uses it."""
        return PhotoCamera(K=self.K, dist=self.dist, size=self.size)

    def c2w_of(self, name: str) -> np.ndarray:
        """The camera-to-world of the registered photo ``name``."""
        return self.c2ws[self.registered.index(name)]


def require_pycolmap():
    """The pycolmap module, or a :class:`~toolkit.errors.ToolkitError` saying how to install it.

    Example:
        >>> try:
        ...     m = require_pycolmap()
        ... except ToolkitError as exc:
        ...     assert SFM_INSTALL in str(exc)
    """
    try:
        import pycolmap
    except ImportError:
        raise ToolkitError(f"--poses sfm needs pycolmap, an optional extra: {SFM_INSTALL}") from None
    return pycolmap


def exif_focal_px(path, size) -> float | None:
    """The focal length in pixels of a photo of ``size`` ``(W, H)`` from its EXIF 35 mm-equivalent
    focal (the 43.27 mm diagonal of a 36 x 24 mm frame across the photo's diagonal), or None when the
    photo has none.

    Example:
        >>> import tempfile, imageio.v3 as iio
        >>> p = os.path.join(tempfile.mkdtemp(), "a.png"); iio.imwrite(p, np.zeros((4, 6, 3), np.uint8))
        >>> exif_focal_px(p, (6, 4)) is None
        True
    """
    from PIL import Image

    try:
        with Image.open(path) as im:
            exif = im.getexif().get_ifd(0x8769)  # the Exif sub-IFD
    except Exception:  # no EXIF, or an unreadable one: no prior
        return None
    f35 = exif.get(0xA405)  # FocalLengthIn35mmFilm
    if not f35:
        return None
    return float(f35) / 43.27 * float(np.hypot(*size))


def colmap_params(model: str, K, dist) -> list:
    """COLMAP's parameter list of ``model`` seeded from a toolkit K and OpenCV ``dist`` (COLMAP
    also puts pixel centres at +0.5, so K carries over unchanged)."""
    K = np.asarray(K, dtype=np.float64)
    d = np.zeros(5)
    d[:len(np.ravel(dist))] = np.ravel(dist)[:5]
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    if model == "OPENCV":
        return [float(v) for v in (fx, fy, cx, cy, d[0], d[1], d[2], d[3])]
    if model == "SIMPLE_RADIAL":
        return [float(v) for v in ((fx + fy) / 2, cx, cy, d[0])]
    if model == "RADIAL":
        return [float(v) for v in ((fx + fy) / 2, cx, cy, d[0], d[1])]
    raise ValueError(f"camera_model must be one of {', '.join(CAMERA_MODELS)}, got {model!r}")


def opencv_camera(model: str, params) -> tuple:
    """``(K, dist)`` (toolkit K, 5 OpenCV coefficients) of a COLMAP camera's ``params``.

    Example:
        >>> K, d = opencv_camera("SIMPLE_RADIAL", [100.0, 32.0, 24.0, 0.1])
        >>> float(K[0, 0]), float(K[1, 1]), d.tolist()
        (100.0, 100.0, [0.1, 0.0, 0.0, 0.0, 0.0])
    """
    p = [float(v) for v in params]
    if model == "OPENCV":
        fx, fy, cx, cy, k1, k2, p1, p2 = p
        dist = [k1, k2, p1, p2, 0.0]
    elif model in ("SIMPLE_RADIAL", "RADIAL"):
        fx = fy = p[0]
        cx, cy = p[1], p[2]
        dist = [p[3], p[4] if model == "RADIAL" else 0.0, 0.0, 0.0, 0.0]
    else:
        raise ValueError(f"camera model {model!r} is not one of {', '.join(CAMERA_MODELS)}")
    return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]]), np.array(dist)


def _say(progress: bool, text: str) -> None:
    if progress:
        print(f"sfm: {text}", file=sys.stderr, flush=True)


def _write_work_images(paths, folder: str, max_size: int) -> tuple:
    """Each photo read upright, resized to ``max_size`` on its longer side (never up) and written
    as ``NNNN.png`` into ``folder``: ``(names, full_size, work_size)``; photos of another size than
    the first are refused."""
    names, full, work = [], None, None
    for i, p in enumerate(paths):
        img = read_image(p)
        size = (img.shape[1], img.shape[0])
        if full is None:
            full = size
            s = min(1.0, max_size / max(size))
            work = (max(8, int(round(size[0] * s))), max(8, int(round(size[1] * s))))
        elif size != full:
            raise ToolkitError(f"photos: {os.path.basename(p)} is {size[0]}x{size[1]}, the others "
                               f"{full[0]}x{full[1]}: structure-from-motion takes photos of one camera and size")
        if work != full:
            img = cv2.resize(img, work, interpolation=cv2.INTER_AREA)
        name = f"{i:04d}.png"
        cv2.imwrite(os.path.join(folder, name), img[..., ::-1])
        names.append(name)
    return names, full, work


def _seed_camera(camera: PhotoCamera | None, first_path, full, work, model: str) -> tuple:
    """The seed K at the working size (from ``camera``, else EXIF, else COLMAP's 1.2 x the longer
    side) with its distortion, and where it came from."""
    s = work[0] / full[0]
    if camera is not None:
        K = camera.K.copy()
        K[0] *= full[0] / camera.size[0]
        K[1] *= full[1] / camera.size[1]
        K[:2] *= s
        # K only: a calibration's distortion may fold inside the frame, which can stop the mapping
        # from initialising; the bundle adjustment fits the distortion from zero
        return colmap_params(model, K, np.zeros(5)), "camera.json (K)"
    f = exif_focal_px(first_path, full)
    source = "EXIF" if f is not None else "default (1.2 x the longer side)"
    f = (f if f is not None else 1.2 * max(full)) * s
    K = np.array([[f, 0, work[0] / 2], [0, f, work[1] / 2], [0, 0, 1.0]])
    return colmap_params(model, K, np.zeros(5)), source


def _extract_and_match(pycolmap, db: str, folder: str, names, params, model: str, matcher: str) -> dict:
    """SIFT features of every image (one shared camera seeded by ``params``), then the matches."""
    t0 = time.perf_counter()
    reader = pycolmap.ImageReaderOptions()
    reader.camera_model = model
    reader.camera_params = ",".join(f"{v:.10g}" for v in params)
    pycolmap.extract_features(db, folder, image_names=names, camera_mode=pycolmap.CameraMode.SINGLE,
                              reader_options=reader, device=pycolmap.Device.cpu)
    t1 = time.perf_counter()
    if matcher == "sequential":
        pycolmap.match_sequential(db, device=pycolmap.Device.cpu)
    else:
        pycolmap.match_exhaustive(db, device=pycolmap.Device.cpu)
    return {"extract": round(t1 - t0, 2), "match": round(time.perf_counter() - t1, 2)}


def _pieces_error(models: dict, name_of: dict) -> ToolkitError:
    """The one-line error of a reconstruction that split into several models: the photos of each."""
    pieces = []
    for rec in sorted(models.values(), key=lambda r: -r.num_reg_images()):
        files = sorted(name_of[rec.image(i).name] for i in rec.reg_image_ids())
        pieces.append(f"{len(files)} photos ({', '.join(files[:4])}{', ...' if len(files) > 4 else ''})")
    return ToolkitError(f"photos: the reconstruction split into {len(models)} pieces that share too few "
                        f"features: {'; '.join(pieces)}: add photos between them")


def _read_model(rec, name_of: dict, order: list, full, work) -> dict:
    """Poses, camera and points of a pycolmap reconstruction, K scaled to the full size."""
    by_name = {}
    for i in rec.reg_image_ids():
        im = rec.image(i)
        w2c = np.eye(4)
        w2c[:3] = np.asarray(im.cam_from_world().matrix(), dtype=np.float64)
        by_name[name_of[im.name]] = np.linalg.inv(w2c)
    registered = [n for n in order if n in by_name]
    cam = next(iter(rec.cameras.values()))
    K, dist = opencv_camera(cam.model.name, cam.params)
    K[0] *= full[0] / work[0]
    K[1] *= full[1] / work[1]
    pts = list(rec.points3D.values())
    return {"registered": registered, "unregistered": [n for n in order if n not in by_name],
            "c2ws": np.stack([by_name[n] for n in registered]), "K": K, "dist": dist,
            "points_xyz": np.array([p.xyz for p in pts], dtype=np.float64).reshape(-1, 3),
            "points_rgb": np.array([p.color for p in pts], dtype=np.uint8).reshape(-1, 3),
            "points_track": np.array([p.track.length() for p in pts], dtype=np.int64),
            "reprojection_error_px": float(rec.compute_mean_reprojection_error())}


def _map(pycolmap, db: str, folder: str, out: str, name_of: dict) -> object:
    """Incremental mapping: the one reconstruction, or the error naming the pieces / the failure."""
    options = pycolmap.IncrementalPipelineOptions()
    options.random_seed = 0
    # COLMAP drops models under 10 photos; a capture of a few photos keeps a model of a third of them
    options.min_model_size = min(10, max(3, len(name_of) // 3))
    models = pycolmap.incremental_mapping(db, folder, out, options=options)
    if not models:
        raise ToolkitError(f"photos: structure-from-motion found no reconstruction from the {len(name_of)} "
                           "photos (too few shared features: more overlap between photos, more texture)")
    models = sorted(models.values(), key=lambda r: -r.num_reg_images())
    inside = {models[0].image(i).name for i in models[0].reg_image_ids()}
    outside = {m.image(i).name for m in models[1:] for i in m.reg_image_ids()} - inside
    if outside:  # other models hold photos the largest lacks: pieces (overlapping leftovers are not)
        raise _pieces_error({i: m for i, m in enumerate(models)}, name_of)
    return models[0]


def reconstruct(paths, camera: PhotoCamera | None = None, max_size: int = 1024, matcher: str = "auto",
                camera_model: str = "OPENCV", progress: bool = True) -> SfmReconstruction:
    """Structure-from-motion over ``paths`` (photos of one camera, in capture order).

    Args:
        camera: seeds the shared camera's K and distortion (else the EXIF focal, else 1.2 x the
            longer side); the bundle adjustment refines the focal and the distortion.
        max_size: the photos' longer side for extraction and mapping (K is returned at full size).
        matcher: ``"exhaustive"``, ``"sequential"`` (video frames) or ``"auto"`` (exhaustive up to
            100 photos, sequential beyond).
        camera_model: ``"OPENCV"`` (fx, fy, k1, k2, p1, p2), ``"SIMPLE_RADIAL"`` (f, k1) or ``"RADIAL"``.
        progress: one line per stage on stderr.

    Raises:
        ToolkitError: pycolmap missing, photos of several sizes, no reconstruction, or one split
            into pieces (each piece's photos named).

    Example:
        >>> reconstruct([], matcher="nearest")
        Traceback (most recent call last):
        ...
        ValueError: matcher must be 'auto', 'exhaustive' or 'sequential', got 'nearest'
    """
    if matcher not in ("auto", "exhaustive", "sequential"):
        raise ValueError(f"matcher must be 'auto', 'exhaustive' or 'sequential', got {matcher!r}")
    colmap_params(camera_model, np.eye(3), np.zeros(5))  # the model's name checked
    paths = [os.fspath(p) for p in paths]
    if len(paths) < 2:
        raise ToolkitError(f"photos: structure-from-motion needs at least 2 photos, got {len(paths)}")
    pycolmap = require_pycolmap()
    pycolmap.logging.minloglevel = 2  # errors only: the stages are reported here, one line each
    matcher = ("exhaustive" if len(paths) <= 100 else "sequential") if matcher == "auto" else matcher
    order = [os.path.basename(p) for p in paths]
    with tempfile.TemporaryDirectory(prefix="toolkit-sfm-") as tmp:
        folder, out = os.path.join(tmp, "images"), os.path.join(tmp, "sparse")
        os.makedirs(folder)
        os.makedirs(out)
        _say(progress, f"reading {len(paths)} photos at {max_size} px")
        names, full, work = _write_work_images(paths, folder, max_size)
        name_of = dict(zip(names, order))
        params, source = _seed_camera(camera, paths[0], full, work, camera_model)
        _say(progress, f"extracting and {matcher} matching (camera {camera_model} seeded by {source})")
        seconds = _extract_and_match(pycolmap, os.path.join(tmp, "db.db"), folder, names, params,
                                     camera_model, matcher)
        _say(progress, f"extracted in {seconds['extract']:.0f} s, matched in {seconds['match']:.0f} s; mapping")
        t0 = time.perf_counter()
        rec = _map(pycolmap, os.path.join(tmp, "db.db"), folder, out, name_of)
        seconds["map"] = round(time.perf_counter() - t0, 2)
        parts = _read_model(rec, name_of, order, full, work)
    _say(progress, f"registered {len(parts['registered'])} of {len(paths)} photos, mean reprojection error "
                   f"{parts['reprojection_error_px']:.2f} px, {len(parts['points_xyz'])} points, "
                   f"mapped in {seconds['map']:.0f} s")
    return SfmReconstruction(size=full, camera_model=camera_model, work_size=work, matcher=matcher,
                             seconds=seconds, **parts)
