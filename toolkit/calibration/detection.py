"""ArUco tag detection in one image (reading photos and detecting over folders: :mod:`.photos`).

Pixel convention (the toolkit's, used by every function here): pixel ``(i, j)`` covers
``[i, i+1] x [j, j+1]``, so its centre is at ``(i + 0.5, j + 0.5)`` and continuous coordinates
start at the image corner. OpenCV's detector reports corners with pixel centres at integer
coordinates; :func:`detect_tags` converts them (:func:`toolkit.cameras.pixels_from_opencv`), and
that is also what makes corners found on a downscaled copy map back to full resolution by a
plain division by the scale.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np

from ..cameras import pixels_from_opencv, pixels_to_opencv

__all__ = [
    "TagDetection",
    "get_dictionary",
    "detect_tags",
    "sharpness",
    "identify_dictionary",
    "refine_corners_edges",
]

#: Dictionaries tried, when the requested one finds nothing, to say which one the photo uses.
COMMON_DICTIONARIES = (
    "DICT_4X4_50", "DICT_5X5_50", "DICT_6X6_50", "DICT_7X7_50", "DICT_ARUCO_ORIGINAL", "DICT_APRILTAG_36h11",
)


@dataclass
class TagDetection:
    """One detected tag.

    Attributes:
        tag_id: the tag's id in its dictionary.
        corners: ``(4, 2)`` float64 pixel corners at full resolution in the toolkit convention
            (pixel centres at +0.5), in ArUco order: top-left, top-right, bottom-right,
            bottom-left of the printed tag (clockwise as seen in the image).

    Example:
        >>> d = TagDetection(3, np.zeros((4, 2)))
        >>> d.tag_id, d.corners.shape
        (3, (4, 2))
    """

    tag_id: int
    corners: np.ndarray = field(repr=False)

    def side_px(self) -> float:
        """Mean side length of the tag in pixels.

        Example:
            >>> TagDetection(0, np.array([[0., 0], [10, 0], [10, 10], [0, 10]])).side_px()
            10.0
        """
        c = self.corners
        return float(np.mean(np.linalg.norm(c - np.roll(c, -1, axis=0), axis=1)))


def get_dictionary(name: str | int):
    """The OpenCV ArUco dictionary called ``name`` (``"DICT_4X4_50"``, ``"4X4_50"`` or the cv2 constant).

    Example:
        >>> get_dictionary("DICT_4X4_50").bytesList.shape[0]
        50
    """
    if isinstance(name, (int, np.integer)) and not isinstance(name, bool):
        return cv2.aruco.getPredefinedDictionary(int(name))
    if not isinstance(name, str):
        raise ValueError(f"dictionary must be a name like 'DICT_4X4_50', got {name!r}")
    key = name.strip()
    if not key.upper().startswith("DICT_"):
        key = "DICT_" + key
    candidates = {n.upper(): n for n in dir(cv2.aruco) if n.startswith("DICT_")}
    if key.upper() not in candidates:
        known = ", ".join(sorted(n for n in candidates.values() if "APRILTAG" not in n or n.endswith("h11")))
        raise ValueError(f"dictionary {name!r} is not an OpenCV ArUco dictionary (known: {known})")
    return cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, candidates[key.upper()]))


def _to_gray(image: np.ndarray) -> np.ndarray:
    if not isinstance(image, np.ndarray) or image.ndim not in (2, 3):
        raise ValueError(f"image must be an (H, W) or (H, W, 3) numpy array, got {getattr(image, 'shape', type(image))}")
    if image.dtype != np.uint8:
        raise ValueError(f"image must be uint8, got {image.dtype}")
    if image.ndim == 3:
        if image.shape[2] == 1:
            return image[..., 0]
        return cv2.cvtColor(image[..., :3], cv2.COLOR_RGB2GRAY)
    return image


def _detector(dictionary) -> "cv2.aruco.ArucoDetector":
    params = cv2.aruco.DetectorParameters()
    params.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_SUBPIX
    params.cornerRefinementWinSize = 5
    params.cornerRefinementMaxIterations = 50
    params.cornerRefinementMinAccuracy = 0.01
    return cv2.aruco.ArucoDetector(dictionary, params)


def detect_tags(
    image: np.ndarray,
    dictionary: str = "DICT_4X4_50",
    max_side: int | None = 2000,
    refine: str = "edges",
) -> list[TagDetection]:
    """Detect ArUco tags in ``image`` (``(H, W, 3)`` RGB or ``(H, W)`` grey, uint8).

    A photo whose longer side exceeds ``max_side`` is downscaled for the detection (area
    interpolation), and the corners are then refined with sub-pixel search on the full-resolution
    image, so they are reported at full resolution either way. ``max_side=None`` never downscales.

    Returns:
        One :class:`TagDetection` per tag, sorted by id, corners ``(4, 2)`` in the toolkit pixel
        convention (centres at +0.5). Tags whose id occurs twice are dropped (ambiguous).

    Example:
        >>> img = np.full((120, 120), 255, np.uint8)
        >>> img[30:90, 30:90] = cv2.aruco.generateImageMarker(get_dictionary("DICT_4X4_50"), 7, 60)
        >>> [d.tag_id for d in detect_tags(img)]
        [7]
        >>> detect_tags(img)[0].corners[0].round()   # the tag's top-left corner is the image point (30, 30)
        array([30., 30.])
    """
    gray = _to_gray(image)
    if refine not in ("edges", "subpix"):
        raise ValueError(f"refine must be 'edges' or 'subpix', got {refine!r}")
    if max_side is not None and (not isinstance(max_side, int) or max_side < 64):
        raise ValueError(f"max_side must be None or an integer >= 64, got {max_side!r}")
    dic = get_dictionary(dictionary) if not isinstance(dictionary, cv2.aruco.Dictionary) else dictionary
    h, w = gray.shape
    scale = 1.0
    small = gray
    if max_side is not None and max(h, w) > max_side:
        scale = max_side / max(h, w)
        small = cv2.resize(gray, (max(1, round(w * scale)), max(1, round(h * scale))), interpolation=cv2.INTER_AREA)
        sx, sy = small.shape[1] / w, small.shape[0] / h
    else:
        sx = sy = 1.0
    corners, ids, _ = _detector(dic).detectMarkers(small)
    if ids is None or len(ids) == 0:
        return []
    ids = ids.reshape(-1)
    out = []
    for c, i in zip(corners, ids):
        c = pixels_from_opencv(c.reshape(4, 2))
        c[:, 0] /= sx
        c[:, 1] /= sy
        out.append(TagDetection(int(i), c))
    if scale != 1.0:
        # refine on the full-resolution image (cornerSubPix works in OpenCV's integer-centre convention)
        pts = pixels_to_opencv(np.concatenate([d.corners for d in out])).astype(np.float32)
        win = max(3, int(round(2.5 / scale)))
        cv2.cornerSubPix(gray, pts, (win, win), (-1, -1),
                         (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 50, 0.01))
        pts = pixels_from_opencv(pts)
        for k, d in enumerate(out):
            d.corners = pts[4 * k:4 * k + 4]
    if refine == "edges":
        for d in out:
            d.corners = refine_corners_edges(gray, d.corners)
    counts = {}
    for d in out:
        counts[d.tag_id] = counts.get(d.tag_id, 0) + 1
    return sorted((d for d in out if counts[d.tag_id] == 1), key=lambda d: d.tag_id)


def identify_dictionary(image: np.ndarray, exclude: str | None = None, max_side: int | None = 1000) -> str | None:
    """The name of the first common dictionary (other than ``exclude``) with a tag in ``image``, else None.

    Used to explain a skipped photo ("it has a DICT_6X6_50 tag, not DICT_4X4_50").

    Example:
        >>> img = np.full((120, 120), 255, np.uint8)
        >>> img[30:90, 30:90] = cv2.aruco.generateImageMarker(get_dictionary("DICT_6X6_50"), 1, 60)
        >>> identify_dictionary(img, exclude="DICT_4X4_50")
        'DICT_6X6_50'
    """
    gray = _to_gray(image)
    ex = get_dictionary(exclude).bytesList.tobytes() if exclude is not None else None
    for name in COMMON_DICTIONARIES:
        dic = get_dictionary(name)
        if ex is not None and dic.bytesList.tobytes() == ex:
            continue
        if detect_tags(gray, dic, max_side=max_side, refine="subpix"):
            return name
    return None


def _edge_sharpness(gray: np.ndarray) -> float:
    gx = cv2.Sobel(gray, cv2.CV_32F, 1, 0, ksize=3) / 8.0
    gy = cv2.Sobel(gray, cv2.CV_32F, 0, 1, ksize=3) / 8.0
    mag = np.sqrt(gx * gx + gy * gy)
    contrast = float(np.percentile(gray, 95) - np.percentile(gray, 5))
    if contrast < 1.0:
        return 0.0
    sel = mag > 0.02 * contrast
    return float(np.percentile(mag[sel], 90) / contrast) if sel.any() else 0.0


def sharpness(image: np.ndarray, corners: np.ndarray | None = None) -> float:
    """A blur measure in 1/pixel for a tag: the 90th percentile of the gradient magnitude over the
    edges of the tag's bounding box, divided by its contrast. A sharp tag scores about 0.5, a
    Gaussian blur of sigma ``s`` pixels about ``0.4 / s`` (so 0.1 is a blur of about 4 px).

    ``corners`` ``(4, 2)`` (toolkit convention) gives the tag; without them the whole image is
    measured, which is only meaningful for a high-contrast picture such as a tag close-up.

    Example:
        >>> img = np.zeros((40, 40), np.uint8); img[:, 20:] = 255
        >>> sharpness(img) > 0.3, sharpness(cv2.GaussianBlur(img, (0, 0), 5)) < 0.12
        (True, True)
    """
    gray = _to_gray(image).astype(np.float32)
    if corners is not None:
        corners = np.asarray(corners, dtype=np.float64)
        if corners.shape != (4, 2):
            raise ValueError(f"corners must have shape (4, 2), got {corners.shape}")
        x0, y0 = np.floor(corners.min(0)).astype(int) - 2
        x1, y1 = np.ceil(corners.max(0)).astype(int) + 2
        gray = gray[max(0, y0):max(0, y1), max(0, x0):max(0, x1)]
    return _edge_sharpness(gray) if gray.size >= 16 else 0.0


def refine_corners_edges(image: np.ndarray, corners: np.ndarray, samples: int = 24, iterations: int = 2) -> np.ndarray:
    """Refine a tag's corners by fitting straight lines to its four outer edges and intersecting them.

    ``cornerSubPix`` (OpenCV's refinement) is made for saddle points; on the outer corner of a black
    square it is biased by the blur (about 0.2 px RMS on our synthetic sets). Here each edge is
    sampled at ``samples`` places, the sub-pixel edge position along the normal is the centroid of
    the intensity gradient, a line is fitted through them, and adjacent lines are intersected
    (about 0.07 px RMS). Falls back to the input corners if the fit is degenerate.

    Args:
        image: ``(H, W)`` or ``(H, W, 3)`` uint8.
        corners: ``(4, 2)`` toolkit-convention corners (centres at +0.5), ArUco order.

    Returns:
        ``(4, 2)`` refined corners.

    Example:
        >>> img = np.full((100, 100), 230, np.uint8); img[30:70, 20:60] = 20
        >>> img = cv2.GaussianBlur(img, (0, 0), 1.0)
        >>> c0 = np.array([[20.4, 29.7], [59.6, 30.3], [60.3, 70.4], [19.8, 69.6]])
        >>> refine_corners_edges(img, c0).round(2).tolist()
        [[20.0, 30.0], [60.0, 30.0], [60.0, 70.0], [20.0, 70.0]]
    """
    gray = _to_gray(image).astype(np.float32)
    c0 = np.asarray(corners, dtype=np.float64)
    if c0.shape != (4, 2):
        raise ValueError(f"corners must have shape (4, 2), got {c0.shape}")
    c = c0.copy()
    for _ in range(iterations):
        side = float(np.mean(np.linalg.norm(c - np.roll(c, -1, 0), axis=1)))
        if side < 6:
            return c0
        hw = float(np.clip(0.07 * side, 1.5, 6.0))  # stay inside the black border (side / 6 for 4x4 tags)
        s = np.linspace(-hw, hw, int(4 * hw) + 1)
        lines = []
        for k in range(4):
            a, b = c[k], c[(k + 1) % 4]
            d = (b - a) / np.linalg.norm(b - a)
            nrm = np.array([-d[1], d[0]])
            t = np.linspace(0.12, 0.88, samples)
            base = a[None] + t[:, None] * (b - a)[None]
            pts = base[:, None, :] + s[None, :, None] * nrm[None, None, :]
            # toolkit -> OpenCV centres for remap
            pcv = pixels_to_opencv(pts).astype(np.float32)
            prof = cv2.remap(gray, pcv[..., 0], pcv[..., 1],
                             cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
            g = np.abs(np.gradient(prof, axis=1))
            g = np.maximum(g - 0.2 * g.max(axis=1, keepdims=True), 0)
            w = g.sum(1)
            ok = w > 1e-6
            if ok.sum() < 4:
                return c0
            off = (g * s[None]).sum(1) / np.maximum(w, 1e-9)
            P = base[ok] + off[ok, None] * nrm[None]
            m = P.mean(0)
            _, _, vt = np.linalg.svd(P - m)
            lines.append((m, vt[0]))
        out = np.empty_like(c)
        for k in range(4):
            (p1, d1), (p2, d2) = lines[(k - 1) % 4], lines[k]
            A = np.stack([d1, -d2], 1)
            if abs(np.linalg.det(A)) < 1e-6:
                return c0
            out[k] = p1 + np.linalg.solve(A, p2 - p1)[0] * d1
        if np.max(np.linalg.norm(out - c0, axis=1)) > 0.1 * side + 2:
            return c0
        c = out
    return c
