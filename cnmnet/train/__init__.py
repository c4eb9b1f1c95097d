"""Training of CNMNet from shards and windows, in the paper's three stages (``cnmnet train``).

- :mod:`~cnmnet.train.run`: :func:`train` (one run from its settings to its folder) and the ``torchrun`` entry.
- :mod:`~cnmnet.train.runtime`: device, DistributedDataParallel, mixed precision, RNG states.
- :mod:`~cnmnet.train.objective`: what a stage trains and its loss terms, the learning rate schedule.
- :mod:`~cnmnet.train.loop`: the :class:`~cnmnet.train.loop.Trainer` of a stage and its callbacks (log,
  progress, validation, checkpoints, interruption).
- :mod:`~cnmnet.train.validation`: validation metrics during training.
- :mod:`~cnmnet.train.checkpoint`: checkpoints with the run state, resume checks, the run folder's rules.
"""

from cnmnet.train.checkpoint import CONFIG_NAME, LAST_CHECKPOINT
from cnmnet.train.loop import TrainingDiverged, TrainingInterrupted
from cnmnet.train.objective import init_depth_heads
from cnmnet.train.run import train
from cnmnet.train.validation import VAL_METRICS

__all__ = ["CONFIG_NAME", "LAST_CHECKPOINT", "VAL_METRICS", "TrainingDiverged", "TrainingInterrupted",
           "init_depth_heads", "train"]
