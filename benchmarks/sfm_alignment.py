"""capture_mouse: the SfM reconstruction (54 object photos, 1024 px, exhaustive, one camera of
``--model``) aligned to the tag frame by the tag's triangulated corners and by the camera centres;
per method the rotation / position disagreement with the tag poses and the height of the
triangulated tag corners above z = 0 (a tilted tag plane shows there).

    python benchmarks/sfm_alignment.py --camera /tmp/camera.json [--model OPENCV] [--cache /tmp/sfm.pkl]

``--cache`` keeps the reconstruction (a pickle) for a rerun. Figures depend on the machine's load.
"""

from __future__ import annotations

import argparse
import os
import pickle
from pathlib import Path

import numpy as np

from toolkit.calibration.capture_poses import detect_photos, pose_frames
from toolkit.calibration.capture_settings import TagSettings, photo_camera
from toolkit.calibration.photos import list_images
from toolkit.calibration.sfm import reconstruct
from toolkit.calibration.sfm_align import align_to_tag, apply_similarity, pose_disagreement, triangulate_corners

REPO = Path(__file__).resolve().parents[1]
DATA = Path(os.environ.get("TOOLKIT_DATA", REPO.parent / "shared" / "data")) / "capture_mouse"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--camera", default="/tmp/camera.json")
    ap.add_argument("--model", default="OPENCV")
    ap.add_argument("--cache")
    args = ap.parse_args(argv)
    paths = list_images(str(DATA / "object"))
    camera = photo_camera(args.camera)
    if args.cache and os.path.isfile(args.cache):
        recon = pickle.load(open(args.cache, "rb"))
    else:
        recon = reconstruct(paths, camera, max_size=1024, camera_model=args.model)
        if args.cache:
            pickle.dump(recon, open(args.cache, "wb"))
    print(f"registered {len(recon.registered)} of {len(paths)}, mean reprojection error "
          f"{recon.reprojection_error_px:.3f} px, {len(recon.points_xyz)} points, seconds {recon.seconds}, "
          f"fx {recon.K[0, 0]:.1f} fy {recon.K[1, 1]:.1f}, dist {np.round(recon.dist, 4).tolist()}")
    tag = TagSettings(tag_size=0.1)
    posed = pose_frames(detect_photos(paths, camera, tag), tag)
    names = [f.file for f in posed.frames]
    tag_c2ws = {f.file: f.pose.c2w for f in posed.frames}
    corners = {f.file: f.record["detections"][0].corners for f in posed.frames}
    pts, _ = triangulate_corners(corners, recon)
    for method in ("corners", "centres"):
        sim, _ = align_to_tag(recon, tag_c2ws, corners, 0.1, method=method)
        rot, pos = pose_disagreement(np.stack([tag_c2ws[n] for n in names]),
                                     apply_similarity(sim, np.stack([recon.c2w_of(n) for n in names])))
        worst = [names[i] for i in np.argsort(-rot)[:3]]
        print(f"{method}: over {len(names)} frames rotation median {np.median(rot):.2f} p90 "
              f"{np.percentile(rot, 90):.2f} max {rot.max():.2f} deg; position median {1000 * np.median(pos):.1f} "
              f"p90 {1000 * np.percentile(pos, 90):.1f} max {1000 * pos.max():.1f} mm; tag corners' z "
              f"{np.round(1000 * sim(pts)[:, 2], 2).tolist()} mm; worst {worst}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
