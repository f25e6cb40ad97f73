"""``python -m psvrl.train``: train a controller (Hydra entry point; default task=qt_servo).

Examples:
    python -m psvrl.train
    python -m psvrl.train collector=multi_sync collector.num_workers=4 algo.lr=3e-4 seed=1
    python -m psvrl.train task.plant.gamma1=0.30 hydra.run.dir=runs/gamma030
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import hydra
from hydra.core.hydra_config import HydraConfig
from omegaconf import DictConfig

from psvrl.config import register_configs

register_configs()


@hydra.main(version_base="1.3", config_path="../conf", config_name="config")
def main(cfg: DictConfig) -> None:
    from psvrl.experiment import Experiment

    run_dir = Path(HydraConfig.get().runtime.output_dir)
    try:
        result = Experiment(cfg, run_dir).run()
    except ValueError as exc:  # bad configuration values: say which, exit non-zero
        print(f"error: {exc}", file=sys.stderr)
        sys.exit(2)
    print(json.dumps({k: result[k] for k in ("h1", "h2", "episode_return", "train_wall_s")}, indent=1))
    print(f"run directory: {run_dir}")


if __name__ == "__main__":
    main()
