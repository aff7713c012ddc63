"""Val PSNR of a trained capture split into the pixels whose rays cross the scene box and the rest
(the room background's share of the error).

    python benchmarks/region_psnr.py DATASET.npz RUN/checkpoint.pt
"""
import json
import sys

import numpy as np
import torch

import toolkit.rays as R
from toolkit.data import load_dataset
from toolkit.occupancy import ray_aabb_distances
from toolkit.pipelines.render import model_from_checkpoint


def db(mse) -> float:
    return float(-10 * np.log10(mse))


def main(data: str, ckpt: str) -> dict:
    """Per val view and on average: PSNR inside the box's pixels, outside them, and over all."""
    torch.set_num_threads(1)
    ds = load_dataset(data)
    model, _ = model_from_checkpoint(ckpt)
    aabb = torch.tensor(ds.aabb, dtype=torch.float32)
    cams = ds.val.cameras
    ins, outs, alls = [], [], []
    for i in range(len(cams)):
        with torch.no_grad():
            rgb = model.render_image(cams, i, ds.near, ds.far, ("rgb",))["rgb"].numpy()
        gt = ds.val.images[i].numpy()
        H, W = gt.shape[:2]
        uv = R.pixel_centers(H, W)
        o, d = R.pixel_to_ray(cams.K[i], cams.c2w[i], uv)
        t0, t1 = ray_aabb_distances(o, d, aabb)
        hit = ((t1 > t0) & (t1 > 0)).numpy().reshape(H, W)
        ins.append(((rgb - gt) ** 2)[hit].mean()); outs.append(((rgb - gt) ** 2)[~hit].mean()); alls.append(((rgb - gt) ** 2).mean())
        print(i, "box share %.2f" % hit.mean(), "in %.2f out %.2f all %.2f" % tuple(db(x) for x in (ins[-1], outs[-1], alls[-1])))
    return {k: float(np.mean([db(x) for x in v])) for k, v in (("in_box_db", ins), ("outside_db", outs), ("all_db", alls))}


if __name__ == "__main__":
    print(json.dumps(main(sys.argv[1], sys.argv[2])))
