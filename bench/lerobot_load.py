"""Load converted datasets with the official ``LeRobotDataset`` and read every item.

Run with a Python that has lerobot (a separate environment: lerobot installed with --no-deps plus
what its dataset code imports, torchcodec and ffmpeg; this script imports nothing of ours):
``python bench/lerobot_load.py DATASET...`` where each DATASET
folder ends in ``<owner>/<name>`` (it is loaded as repo_id ``<owner>/<name>`` offline). lerobot
0.3.x reads format v2.1, 0.4.x reads v3.0. Prints, per dataset, episodes, frames, video keys, the
items read (every video frame is decoded, so lerobot's timestamp checks run), a delta_timestamps
query and the statistics keys.
"""

from __future__ import annotations

import argparse
import os
from importlib.metadata import version
from pathlib import Path


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("datasets", type=Path, nargs="+",
                        help="LeRobot dataset folders, each ending in <owner>/<name>")
    args = parser.parse_args(argv)  # before lerobot's import: --help needs no lerobot
    os.environ["HF_HUB_OFFLINE"] = "1"
    import torch
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    for root in args.datasets:
        repo_id = f"{root.parent.name}/{root.name}"
        dataset = LeRobotDataset(repo_id=repo_id, root=root)
        print(
            f"lerobot {version('lerobot')} {root}: {dataset.num_episodes} episodes, "
            f"{dataset.num_frames} frames, videos {dataset.meta.video_keys}"
        )
        count = 0
        for batch in torch.utils.data.DataLoader(dataset, batch_size=8, num_workers=0):
            count += int(batch["index"].shape[0])
        print(f"  read {count} items; keys {sorted(dataset[0])}")
        key = dataset.meta.video_keys[0]
        period = 1 / dataset.fps
        shifted = LeRobotDataset(
            repo_id=repo_id, root=root, delta_timestamps={key: [-period, 0.0], "action": [0.0, period]}
        )
        item = shifted[min(5, len(shifted) - 1)]
        print(f"  delta_timestamps: {key} {tuple(item[key].shape)}, action {tuple(item['action'].shape)}")
        print(f"  stats keys: {sorted(dataset.meta.stats['observation.state'])}")


if __name__ == "__main__":
    main()
