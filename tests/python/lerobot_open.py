"""Open an lmoe recording with the LeRobot library (0.4, LeRobotDataset v3) and print what it
sees (one JSON line).

usage: lerobot_open.py DIR
"""

import json
import os
import sys

# A local dataset: never ask the Hugging Face hub (offline machines, CI).
os.environ.setdefault("HF_HUB_OFFLINE", "1")

from lerobot.datasets.lerobot_dataset import LeRobotDataset


def main():
    ds = LeRobotDataset("lmoe/recording", root=sys.argv[1])
    item = ds[0]
    print(json.dumps({
        "len": len(ds),
        "episodes": ds.num_episodes,
        "features": sorted(ds.features),
        "state": [float(v) for v in item["observation.state"]],
        "image_shape": list(item["observation.images.camera"].shape),
        "task": item["task"],
    }))


if __name__ == "__main__":
    main()
