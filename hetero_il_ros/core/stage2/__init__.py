"""Stage 2: SAC on the learned reward log f while f is refined against the agent (Algorithm 2).

A ROS node (or a script) builds a `Stage2Trainer` — `Stage2Trainer.from_stage1(...)` after Stage 1,
or `Stage2Trainer.resume(checkpoint_dir, dataset)` — then calls `step()` or
`run(iterations, progress=callback)`; every iteration returns an `IterationRecord`.
"""

from hetero_il_ros.core.stage2.config import METHODS, SACConfig, Stage2Config
from hetero_il_ros.core.stage2.trainer import IterationRecord, Stage2Trainer

__all__ = ["METHODS", "IterationRecord", "SACConfig", "Stage2Config", "Stage2Trainer"]
