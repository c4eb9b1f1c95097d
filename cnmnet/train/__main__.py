"""``torchrun --nproc_per_node=N -m cnmnet.train CONFIG.yaml [section.field=value ...] [--resume]``."""

from cnmnet.train.run import main_torchrun

main_torchrun()
