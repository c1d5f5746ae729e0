"""The MuJoCo wiping task with force end to end: demonstrations -> AWP (+ force predictor) -> evaluation.

    python recipes/contact/main.py                               # nominal + tilt / friction / mass shifts
    python recipes/contact/main.py model.with_force=false name=no_force   # the "without force predictor" row
    torchrun --nproc_per_node=2 recipes/contact/main.py          # DDP

The same steps as ``recipes/pusht/main.py`` (:func:`awp_rl.builders.run_recipe`): the scripted
force-feedback expert (``awp_rl/envs/contact_expert.py``) on seeds >= 100000, two camera views
(static, wrist) for the world model, the wrist force/torque in the force-predictor stream
(quantile-normalised), evaluation on seeds 0.. in every ``eval.domains`` entry.
"""
import os

os.environ.setdefault("MUJOCO_GL", "egl")  # before anything imports mujoco (torchrl.envs does)

import hydra  # noqa: E402
from omegaconf import DictConfig  # noqa: E402

from awp_rl.builders import check_config, run_recipe  # noqa: E402

CONFIG = os.path.join(os.path.dirname(os.path.abspath(__file__)), "config.yaml")


@hydra.main(config_path=".", config_name="config", version_base="1.3")
def main(cfg: DictConfig) -> dict:
    check_config(cfg, CONFIG)  # a key config.yaml lacks (a misspelt preset field, a + override) is refused
    return run_recipe(cfg)


if __name__ == "__main__":
    main()
