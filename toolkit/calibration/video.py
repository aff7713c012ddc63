"""A video as a capture's input: its frames read upright (the display rotation phones record),
the sharpest frame of each window kept, and written as JPEGs in order.

The frames are decoded by imageio v3's ``pyav`` plugin (the ``av`` package, an optional extra:
``pip install -e ".[video]"``); the display rotation is read from PyAV's ``VideoFrame.rotation``
(the stream's display matrix, counter-clockwise degrees), which imageio's plugin does not apply.
Neither is imported by ``import toolkit``: only the functions that read or write a video import it.

:func:`extract_frames` splits the video into windows of ``ceil(n_frames / max_frames)`` frames and
keeps, of each, the frame with the largest variance of the Laplacian (:func:`laplacian_variance`,
the usual focus and motion-blur measure); :class:`VideoFrames` lists the written frames in video
order (their names sort in that order too), so a sequential matcher can pair each with its neighbours.

Example:
    >>> ".mov" in VIDEO_EXTENSIONS, is_video("IMG_1.jpg")
    (True, False)
"""

from __future__ import annotations

import contextlib
import math
import os
import shutil
import stat
import tempfile
from dataclasses import dataclass

import cv2
import numpy as np

__all__ = ["VIDEO_EXTENSIONS", "INSTALL_HINT", "DEFAULT_MAX_FRAMES", "VideoFrames", "is_video", "require_av",
           "laplacian_variance", "rotate_upright", "sharpest_in_windows", "video_info", "extract_frames",
           "check_frames_dir", "frames_dir_for", "extracted_frames", "write_video", "video_from_photos"]

#: The file extensions read as a video (case-insensitive).
VIDEO_EXTENSIONS = (".mp4", ".mov", ".m4v", ".avi", ".mkv")
#: What to run when the video backend is missing.
INSTALL_HINT = 'reading a video needs PyAV: pip install -e ".[video]" (or pip install av)'
#: Frames kept by default: a 30 s phone video gives this many, one per ~0.4 s.
DEFAULT_MAX_FRAMES = 80
#: The sharpness is measured on a copy whose longer side is at most this (4K frames are costly).
SHARPNESS_MAX_SIDE = 1920


@dataclass(frozen=True)
class VideoFrames:
    """The frames :func:`extract_frames` kept and wrote.

    Attributes:
        paths: the JPEGs written, in video order (the order a sequential matcher pairs them in).
        indices: each kept frame's index in the decoded video; times_s: its time (index / fps).
        sharpness: each kept frame's variance of the Laplacian (:func:`laplacian_variance`).
        n_decoded: frames decoded; window: frames per window; fps: the stream's average rate.
        rotation_deg: the display rotation applied (counter-clockwise degrees: 0, 90, 180 or 270).
        size: ``(W, H)`` of the written (upright) frames; seconds: time spent.
    """

    paths: list
    indices: list
    times_s: list
    sharpness: list
    n_decoded: int
    window: int
    fps: float
    rotation_deg: int
    size: tuple
    seconds: float

    def report(self, video, frames_dir=None) -> dict:
        """The report's ``video`` entry (JSON-ready) for the file ``video``, its frames in
        ``frames_dir`` (default: the folder they were written to)."""
        if frames_dir is None:
            frames_dir = os.path.dirname(self.paths[0]) if self.paths else None
        return {"file": os.fspath(video), "frames_dir": None if frames_dir is None else os.fspath(frames_dir),
                "n_decoded": self.n_decoded, "n_kept": len(self.paths), "window": self.window,
                "fps": round(self.fps, 3), "rotation_deg": self.rotation_deg, "frame_size": list(self.size),
                "order": "sequential", "seconds": round(self.seconds, 2),
                "frames": [{"file": os.path.basename(p), "index": i, "time_s": round(t, 3),
                            "laplacian_variance": round(s, 2)}
                           for p, i, t, s in zip(self.paths, self.indices, self.times_s, self.sharpness)]}


def is_video(path) -> bool:
    """Whether ``path`` is a regular file with a video extension (:data:`VIDEO_EXTENSIONS`).

    Example:
        >>> import tempfile
        >>> p = os.path.join(tempfile.mkdtemp(), "walk.MP4"); _ = open(p, "wb").write(b"")
        >>> is_video(p), is_video(os.path.dirname(p)), is_video("missing.mp4")
        (True, False, False)
    """
    p = os.fspath(path)
    if not p.lower().endswith(VIDEO_EXTENSIONS):
        return False
    try:
        return stat.S_ISREG(os.stat(p).st_mode)
    except (OSError, ValueError):
        return False


def require_av():
    """The ``av`` module, or ImportError saying in one line how to install it.

    Example:
        >>> try:
        ...     _ = require_av()
        ... except ImportError as exc:
        ...     assert "pip install" in str(exc)
    """
    try:
        import av
    except ImportError:
        raise ImportError(INSTALL_HINT) from None
    return av


def laplacian_variance(image: np.ndarray) -> float:
    """The variance of the image's Laplacian (3x3 kernel, on its gray levels 0..255): large for a
    sharp image, small for one blurred by focus or motion (it compares frames of one scene).

    Example:
        >>> rng = np.random.default_rng(0)
        >>> img = (rng.random((64, 64, 3)) * 255).astype(np.uint8)
        >>> laplacian_variance(img) > 10 * laplacian_variance(cv2.GaussianBlur(img, (0, 0), 2))
        True
    """
    img = np.asarray(image)
    gray = cv2.cvtColor(img, cv2.COLOR_RGB2GRAY) if img.ndim == 3 else img
    side = max(gray.shape[:2])
    if side > SHARPNESS_MAX_SIDE:
        s = SHARPNESS_MAX_SIDE / side
        gray = cv2.resize(gray, (round(gray.shape[1] * s), round(gray.shape[0] * s)), interpolation=cv2.INTER_AREA)
    return float(cv2.Laplacian(gray.astype(np.float32), cv2.CV_32F, ksize=1).var())


def rotate_upright(image: np.ndarray, rotation_deg: float) -> np.ndarray:
    """The frame as it is displayed: ``image`` turned counter-clockwise by ``rotation_deg`` (PyAV's
    ``VideoFrame.rotation``, the display matrix's angle; a portrait phone video is stored sideways
    with -90 or 90). Only multiples of 90 are accepted.

    Example:
        >>> a = np.arange(6).reshape(2, 3)
        >>> rotate_upright(a, 90).tolist(), rotate_upright(a, -90).tolist(), rotate_upright(a, 180).tolist()
        ([[2, 5], [1, 4], [0, 3]], [[3, 0], [4, 1], [5, 2]], [[5, 4, 3], [2, 1, 0]])
        >>> rotate_upright(a, 45)
        Traceback (most recent call last):
        ...
        ValueError: video rotation 45 deg is not a multiple of 90
    """
    if not float(rotation_deg) % 90 == 0:
        raise ValueError(f"video rotation {rotation_deg:g} deg is not a multiple of 90")
    k = int(round(rotation_deg / 90)) % 4
    return np.ascontiguousarray(np.rot90(image, k)) if k else image


def sharpest_in_windows(frames, window: int, score=laplacian_variance):
    """Yield ``(index, frame, score)`` for the best-scored frame of each run of ``window`` frames
    (the last run may be shorter); only one window's best frame is held at a time.

    Example:
        >>> list(sharpest_in_windows([3, 9, 1, 4, 2], 2, score=float))
        [(1, 9, 9.0), (3, 4, 4.0), (4, 2, 2.0)]
    """
    if window < 1:
        raise ValueError(f"window must be >= 1, got {window}")
    best = None
    for i, frame in enumerate(frames):
        s = score(frame)
        if best is None or s > best[2]:
            best = (i, frame, s)
        if (i + 1) % window == 0:
            yield best
            best = None
    if best is not None:
        yield best


def video_info(path) -> dict:
    """``{"n_frames", "fps", "rotation_deg", "stored_size"}`` of a video's first video stream:
    the frame count from the container (``stream.frames``, else duration x rate, else its packets
    counted), the display rotation of its first frame (counter-clockwise degrees, 0 when it has
    none), ``(W, H)`` as stored.

    Raises:
        ImportError: PyAV is not installed (how to install it); ValueError: no video stream or an unreadable file.

    Example:
        >>> import tempfile
        >>> p = os.path.join(tempfile.mkdtemp(), "a.mp4"); _ = open(p, "wb").write(b"not a video")
        >>> import pytest; _ = pytest.importorskip("av", reason=INSTALL_HINT)
        >>> video_info(p)
        Traceback (most recent call last):
        ...
        ValueError: video '...a.mp4' could not be read: ...
    """
    av = require_av()
    p = os.fspath(path)
    try:
        with av.open(p) as container:
            if not container.streams.video:
                raise ValueError(f"video {p!r} holds no video stream")
            stream = container.streams.video[0]
            fps = float(stream.average_rate or stream.guessed_rate or 0) or 30.0
            n = int(stream.frames or 0)
            if n <= 0 and stream.duration and stream.time_base:
                n = int(round(float(stream.duration * stream.time_base) * fps))
            first = next(container.decode(video=0), None)
            if first is None:
                raise ValueError(f"video {p!r} holds no decodable frame")
        if n <= 0:  # neither a frame count nor a duration in the container: count the packets
            with av.open(p) as container:
                n = sum(1 for packet in container.demux(video=0) if packet.size)
        return {"n_frames": n, "fps": fps, "rotation_deg": int(round(first.rotation or 0)),
                "stored_size": (int(first.width), int(first.height))}
    except av.FFmpegError as exc:
        raise ValueError(f"video {p!r} could not be read: {exc}") from None


def _frame_name(index: int) -> str:
    return f"frame_{index:06d}.jpg"


def extract_frames(video, out_dir, max_frames: int = DEFAULT_MAX_FRAMES, quality: int = 95,
                   progress: bool = False) -> VideoFrames:
    """Decode ``video``, turn each frame upright, keep the sharpest of each window (at most
    ``max_frames`` frames, evenly over the video) and write them to ``out_dir`` as
    ``frame_<index>.jpg`` (JPEG ``quality``; the folder is created).

    Raises:
        ImportError: PyAV is missing; ValueError: the file cannot be decoded or holds no frame.

    Example:
        >>> import tempfile
        >>> d = tempfile.mkdtemp()
        >>> import pytest; _ = pytest.importorskip("av", reason=INSTALL_HINT)
        >>> frames = [np.full((32, 48, 3), 40 * i, np.uint8) for i in range(6)]
        >>> write_video(os.path.join(d, "v.mp4"), frames, fps=6)
        >>> out = extract_frames(os.path.join(d, "v.mp4"), os.path.join(d, "frames"), max_frames=3)
        >>> out.window, len(out.paths), out.size, os.path.basename(out.paths[0])
        (2, 3, (48, 32), 'frame_000000.jpg')
    """
    import time

    import imageio.v3 as iio

    from ..data.images import check_regular_file

    t0 = time.perf_counter()
    if int(max_frames) < 1:
        raise ValueError(f"max_frames must be >= 1, got {max_frames}")
    p = os.fspath(check_regular_file(video, "video"))
    info = video_info(p)
    window = max(1, math.ceil(info["n_frames"] / int(max_frames))) if info["n_frames"] > 0 else 1
    os.makedirs(out_dir, exist_ok=True)
    kept = _write_sharpest(iio.imiter(p, plugin="pyav", thread_type="AUTO"), window, info, out_dir, quality, progress)
    if not kept:
        raise ValueError(f"video {p!r} holds no decodable frame")
    n_decoded = kept.pop()
    paths, indices, scores, size = zip(*kept)
    return VideoFrames(paths=list(paths), indices=list(indices), times_s=[i / info["fps"] for i in indices],
                       sharpness=list(scores), n_decoded=n_decoded, window=window, fps=info["fps"],
                       rotation_deg=info["rotation_deg"] % 360, size=size[0], seconds=time.perf_counter() - t0)


def _write_sharpest(frames, window, info, out_dir, quality, progress) -> list:
    """Write the sharpest frame of each window: ``[(path, index, score, (W, H)), ..., n_decoded]``."""
    from tqdm import tqdm

    counted = [0]

    def upright():
        for frame in tqdm(frames, desc="video", unit="frame", total=info["n_frames"] or None, disable=not progress):
            counted[0] += 1
            yield rotate_upright(frame, info["rotation_deg"])

    kept = []
    for index, frame, score in sharpest_in_windows(upright(), window):
        path = os.path.join(os.fspath(out_dir), _frame_name(index))
        if not cv2.imwrite(path, cv2.cvtColor(frame, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, int(quality)]):
            raise ValueError(f"could not write the frame {path!r}")
        kept.append((path, index, score, (frame.shape[1], frame.shape[0])))
    return kept + [counted[0]] if kept else []


def write_video(path, frames, fps: float = 30.0, rotation_deg: int = 0, crf: int = 18) -> None:
    """Write ``frames`` (``(H, W, 3)`` uint8 RGB, even sizes) as an H.264 video at ``fps``, with a
    display rotation of ``rotation_deg`` (counter-clockwise degrees, as :func:`rotate_upright`
    reads it back) in its metadata; ``crf`` the x264 quality (lower: better).

    Example:
        >>> import tempfile
        >>> p = os.path.join(tempfile.mkdtemp(), "v.mp4")
        >>> import pytest; _ = pytest.importorskip("av", reason=INSTALL_HINT)
        >>> write_video(p, [np.zeros((16, 24, 3), np.uint8)] * 3, fps=3, rotation_deg=90)
        >>> video_info(p)["rotation_deg"], video_info(p)["stored_size"]
        (90, (24, 16))
    """
    av = require_av()
    frames = iter(frames)
    first = np.asarray(next(frames))
    H, W = first.shape[:2]
    if H % 2 or W % 2:
        raise ValueError(f"H.264 frames need even sizes, got {W}x{H}")
    with av.open(os.fspath(path), "w") as container:
        stream = container.add_stream("libx264", rate=int(round(fps)), options={"crf": str(int(crf))})
        stream.width, stream.height, stream.pix_fmt = W, H, "yuv420p"
        if rotation_deg:
            stream.set_display_rotation(int(rotation_deg))
        for frame in _chain(first, frames):
            for packet in stream.encode(av.VideoFrame.from_ndarray(np.ascontiguousarray(frame), format="rgb24")):
                container.mux(packet)
        for packet in stream.encode():
            container.mux(packet)


def _chain(first, rest):
    yield first
    yield from rest


def check_frames_dir(path) -> str:
    """``path`` as a folder :func:`extract_frames` may fill: new, empty, or holding only the
    ``frame_*.jpg`` of an earlier extraction (which a new one replaces); else ValueError.

    Example:
        >>> import tempfile
        >>> d = tempfile.mkdtemp(); _ = open(os.path.join(d, "notes.txt"), "w").write("mine")
        >>> check_frames_dir(d)
        Traceback (most recent call last):
        ...
        ValueError: frames folder '...' holds files that are not extracted frames (notes.txt): give another --frames-dir
    """
    p = os.fspath(path)
    if os.path.lexists(p) and not os.path.isdir(p):
        raise ValueError(f"frames folder {p!r} is a file, not a folder: give another --frames-dir")
    if os.path.isdir(p):
        others = sorted(n for n in os.listdir(p) if not _is_frame_name(n))
        if others:
            listed = ", ".join(others[:3]) + (", ..." if len(others) > 3 else "")
            raise ValueError(f"frames folder {p!r} holds files that are not extracted frames ({listed}): "
                             "give another --frames-dir")
    return p


def frames_dir_for(out) -> str:
    """The folder a video's frames are written to beside the file made from them: ``data.npz`` ->
    ``data.frames``, ``camera.json`` -> ``camera.frames``.

    Example:
        >>> frames_dir_for("out/data.npz"), frames_dir_for("camera.json"), frames_dir_for("out/data")
        ('out/data.frames', 'camera.frames', 'out/data.frames')
    """
    return os.path.splitext(os.fspath(out))[0] + ".frames"


@contextlib.contextmanager
def extracted_frames(video, frames_dir, max_frames: int = DEFAULT_MAX_FRAMES, progress: bool = False):
    """Extract ``video``'s frames (:func:`extract_frames`) for the ``with`` block, and keep them in
    ``frames_dir`` only if the block ends without an error.

    The frames are written to a temporary folder beside ``frames_dir`` and the block reads them
    there. On success that folder replaces ``frames_dir``: an earlier extraction is removed, and
    any other content is refused before the work starts (:func:`check_frames_dir`). On an error
    the folder is removed and ``frames_dir`` is left as it was.

    Yields:
        the :class:`VideoFrames` of the temporary folder.

    Example:
        >>> d = tempfile.mkdtemp(); _ = open(os.path.join(d, "notes.txt"), "w").write("mine")
        >>> with extracted_frames("walk.mp4", d) as frames:
        ...     pass
        Traceback (most recent call last):
        ...
        ValueError: frames folder '...' holds files that are not extracted frames (notes.txt): give another --frames-dir
    """
    target = os.path.abspath(check_frames_dir(frames_dir))
    parent = os.path.dirname(target)
    os.makedirs(parent, exist_ok=True)
    tmp = tempfile.mkdtemp(dir=parent, prefix=f".{os.path.basename(target)}.")
    try:
        yield extract_frames(video, tmp, max_frames=max_frames, progress=progress)
        if os.path.isdir(target):
            shutil.rmtree(target)  # an earlier extraction only (check_frames_dir)
        os.replace(tmp, target)
    finally:
        if os.path.isdir(tmp):
            shutil.rmtree(tmp)


def _is_frame_name(name: str) -> bool:
    return name.startswith("frame_") and name.endswith(".jpg") and name[6:-4].isdigit()


def video_from_photos(photos, path, width: int = 600, blur_sigmas=(1.5, 0.0, 3.0), fps: float = 30.0,
                      rotation_deg: int = 0) -> list:
    """Write a test video made from photos (read upright, resized to ``width``, the height rounded
    to even): one frame per blur of ``blur_sigmas`` (Gaussian sigma in pixels, 0 = the photo as it is)
    for each photo, the blurs' order shifted by one from photo to photo. With ``rotation_deg`` the
    frames are stored turned by ``-rotation_deg`` and the display rotation says ``rotation_deg``,
    as a phone does, so a reader that honours it sees them upright.

    Returns:
        the index of the least blurred frame of each photo (the one an extraction with windows of
        ``len(blur_sigmas)`` frames should keep).

    Example:
        >>> import tempfile, imageio.v3 as iio
        >>> import pytest; _ = pytest.importorskip("av", reason=INSTALL_HINT)
        >>> d = tempfile.mkdtemp(); rng = np.random.default_rng(0)
        >>> for name in ("a.png", "b.png"):
        ...     iio.imwrite(os.path.join(d, name), (rng.random((60, 80, 3)) * 255).astype(np.uint8))
        >>> video_from_photos([os.path.join(d, n) for n in ("a.png", "b.png")], os.path.join(d, "v.mp4"), width=40)
        [1, 3]
    """
    from .photos import read_image

    sigmas = [float(s) for s in blur_sigmas]
    sharpest = []

    def frames():
        for i, p in enumerate(photos):
            img = read_image(p)
            h = 2 * max(1, round(width * img.shape[0] / img.shape[1] / 2))
            img = cv2.resize(img, (int(width), h), interpolation=cv2.INTER_AREA)
            order = sigmas[i % len(sigmas):] + sigmas[:i % len(sigmas)]
            sharpest.append(i * len(sigmas) + int(np.argmin(order)))
            for s in order:
                frame = cv2.GaussianBlur(img, (0, 0), s) if s > 0 else img
                yield rotate_upright(frame, -rotation_deg) if rotation_deg else frame

    write_video(path, frames(), fps=fps, rotation_deg=rotation_deg)
    return sharpest
