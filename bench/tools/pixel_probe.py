#!/usr/bin/env python3
"""The probe's baseline without a backbone: ridge regression from raw downsampled pixels.

Reads a file of `bench/metaworld/lmoe_metaworld.py probe` (a header naming the targets and
how many are gated, then one frame a line: split, PNG, target values), fits a ridge in its
dual form from each frame's pixels (SIDE x SIDE, RGB in [0, 1], centred on the training
frames) to the gated targets on the training split, and prints the held-out R^2 of each
gated target for a few ridge strengths, then each task's held-out squared error beside its
variance at lambda 1. What `lmoe sim probe --frames` measures of the backbone's tokens,
measured of the pixels themselves: a backbone that does worse than this loses the objects.

    python3 bench/tools/pixel_probe.py FRAMES.jsonl [SIDE]   # SIDE: 56 by default

Needs numpy and Pillow.
"""

import base64
import io
import json
import sys

import numpy as np
from PIL import Image


def main():
    path = sys.argv[1]
    side = int(sys.argv[2]) if len(sys.argv) > 2 else 56
    with open(path) as f:
        header = json.loads(f.readline())
        gated = header["gated"]
        rows = []
        for line in f:
            if not line.strip():
                continue
            d = json.loads(line)
            im = Image.open(io.BytesIO(base64.b64decode(d["png"]))).convert("RGB").resize((side, side), Image.BILINEAR)
            rows.append((d["split"], d.get("task", ""), np.asarray(im, np.float64).ravel() / 255.0,
                         np.array(d["target"][:gated])))
    x = np.stack([r[2] for r in rows])
    y = np.stack([r[3] for r in rows])
    split = np.array([r[0] for r in rows])
    task = np.array([r[1] for r in rows])
    train, held = split == "train", split == "held_out"
    xc = x - x[train].mean(0)
    ym = y[train].mean(0)
    k = xc[train] @ xc[train].T
    kt = xc[held] @ xc[train].T
    names = header["targets"][:gated]
    for lam in (1e-2, 1e-1, 1.0, 10.0, 100.0):
        alpha = np.linalg.solve(k + lam * np.eye(len(k)), y[train] - ym)
        pred = kt @ alpha + ym
        r2 = 1 - ((y[held] - pred) ** 2).sum(0) / ((y[held] - y[held].mean(0)) ** 2).sum(0)
        print(f"lambda {lam:g}: held-out R^2 " + ", ".join(f"{n} {v:.4f}" for n, v in zip(names, r2)))
        if lam == 1.0:
            for t in sorted(set(task[held])):
                m = task[held] == t
                err = ((y[held][m] - pred[m]) ** 2).mean(0)
                print(f"  {t}: squared error {np.round(err, 5).tolist()}, variance {np.round(y[held][m].var(0), 5).tolist()}")


if __name__ == "__main__":
    main()
