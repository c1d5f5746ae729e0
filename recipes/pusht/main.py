"""PushT end to end: expert demonstrations -> tokenizer -> AWP offline -> evaluation -> results table.

    python recipes/pusht/main.py                          # the README's main job (preset=main)
    python recipes/pusht/main.py preset=small             # the full small run (see the README)
    python recipes/pusht/main.py resume=true              # continue an interrupted run
    torchrun --nproc_per_node=2 recipes/pusht/main.py     # DDP (gloo on CPU, nccl on GPU)

The steps (:func:`awp_rl.builders.run_recipe`, shared with ``recipes/contact``)::

    storage   = make_dataset(cfg)                       # scripted expert, seeds >= 100000
    tokenizer = make_trained_tokenizer(cfg, storage)    # E(.); trained when trainable
    policy    = make_policy(cfg, tokenizer, make_normalizers(cfg, storage))
    trainer   = make_trainer(cfg, policy, storage)      # AdamW, paper schedule, EMA, checkpoints
    trainer.train()                                     # AWPLoss: p_a L1 + (1 - p_a) L2
    rows      = run_evaluation(cfg, make_methods(cfg, trainer.eval_policy))   # + random, same seeds
    write_report(cfg, rows)                             # results/pusht/<name>.md|json|_scores.png

Demonstrations, the tokenizer, checkpoints and logs go to ``output_dir`` (``outputs/pusht/<name>``).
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
